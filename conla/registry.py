"""The table of jobs: every ``conla`` subcommand, ``jobs/<name>.py`` entry point and pipeline stage
is one of these (each :class:`~conla.job.Job` is declared next to its body)."""

from __future__ import annotations

from conla.data.prepare import PREPARE
from conla.eval.evaluate import EVALUATE
from conla.job import Job
from conla.pipeline import PIPELINE
from conla.serve.lifecycle import SERVE
from conla.sim.demos import SIM_DEMOS
from conla.sim.simulate import SIMULATE
from conla.table1 import TABLE1
from conla.train.latents import LABEL_LATENTS
from conla.train.plan import PLAN_MEMORY
from conla.train.policy_train import STAGE2, STAGE3
from conla.train.stage1 import STAGE1
from conla.tune.sweep import SWEEP

JOBS: dict[str, Job] = {
    job.name: job
    for job in (
        PREPARE,
        STAGE1,
        LABEL_LATENTS,
        STAGE2,
        STAGE3,
        PLAN_MEMORY,
        SERVE,
        EVALUATE,
        SWEEP,
        SIMULATE,
        SIM_DEMOS,
        TABLE1,
        PIPELINE,
    )
}
