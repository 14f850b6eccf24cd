"""The table of jobs: every ``conla`` subcommand, ``jobs/<name>.py`` entry point and pipeline stage
is one of these (each :class:`~conla.job.Job` is declared next to its body)."""

from __future__ import annotations

from conla.data.latents import LABEL_LATENTS
from conla.data.prepare import PREPARE
from conla.eval.evaluate import EVALUATE
from conla.job import Job
from conla.pipeline import PIPELINE
from conla.serve.app import ServeConfig
from conla.train.policy_config import Stage2Config
from conla.train.policy_train import STAGE2, STAGE3
from conla.train.stage1 import STAGE1
from conla.tune import SweepConfig


def _serve(ctx):
    from conla.serve.app import serve_policy

    return serve_policy(ctx.cfg)  # checks, prints the URL and a curl example, blocks until Ctrl-C


def _plan_memory(ctx):
    from conla.plan import run_plan_memory

    return run_plan_memory(ctx.cfg)


def _format_plan(plan) -> str:
    from conla.plan import format_plan

    return format_plan(plan).rstrip("\n")


def _sweep(ctx):
    from conla.tune import run_sweep

    return run_sweep(ctx.cfg)


PLAN_MEMORY = Job(
    name="plan-memory",
    config=Stage2Config,
    body=_plan_memory,
    help="per-GPU memory of the policy under ZeRO-2/3 for 1-64 GPUs (no GPU or weights needed)",
    uses_output=False,
    tracked=False,
    ray=False,
    describe=_format_plan,
)
SERVE = Job(
    name="serve",
    config=ServeConfig,
    body=_serve,
    help="the stage-3 policy over HTTP (Ray Serve), 127.0.0.1 by default",
    uses_output=False,
    tracked=False,
    ray=False,  # Serve starts Ray itself (and stops it with the server when it started it)
    describe=lambda served: "",
)
SWEEP = Job(
    name="sweep",
    config=SweepConfig,
    body=_sweep,
    help="Ray Tune sweeps over stage-1 keys (each trial a Ray Train run)",
    uses_output=False,
    tracked=False,
    ray=False,
)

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
        PIPELINE,
    )
}
