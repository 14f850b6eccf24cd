"""A Ray Data worker of ``conla prepare`` killed from outside (SIGKILL, as the OOM killer or a lost
node would) while it runs a decode task or a write task, on local data: Ray reruns the task, the job
finishes, and the output is what a run without the kill writes, row for row: every good clip's pairs
once, the same rejects, and only whole Parquet files under ``pairs/``."""

from __future__ import annotations

import json

import pytest

from conla.config import build
from conla.data.config import PrepareConfig
from conla.data.sample import dataset_section
from tests.faults import fault_config, kill_while_running, local_outputs


def prepare_config(dataset: dict, out: str) -> PrepareConfig:
    return build(PrepareConfig, fault_config(dataset, out))


@pytest.fixture(scope="module")
def baseline(ray_cluster, sample_dir, tmp_path_factory):
    """The same config, run without a fault: its pair rows and reject rows."""
    from conla.data.prepare import prepare

    out = tmp_path_factory.mktemp("baseline")
    prepare(prepare_config(dataset_section(sample_dir, "ssv2"), str(out)))
    return local_outputs(out)


@pytest.mark.parametrize("task", ["MapBatches(decode_batch)", "Write"])
def test_a_killed_prepare_worker_is_rerun_and_every_pair_is_written_once(
    ray_cluster, sample_dir, baseline, tmp_path, task
):
    from conla.data.prepare import prepare

    out = tmp_path / "prepared"
    cfg = prepare_config(dataset_section(sample_dir, "ssv2"), str(out))
    result, victim, after = kill_while_running(lambda: prepare(cfg), f"ray::{task}")
    print(f"killed {victim!r}; prepare finished {after:.1f} s later")
    pairs, rejects = local_outputs(out)
    good_pairs, good_rejects = baseline
    assert len(pairs) == len(good_pairs) == 4 * 12  # 12 good clips of the sample, 4 pairs each
    assert pairs == good_pairs  # the same rows, none lost, none twice
    assert rejects == good_rejects and len(rejects) == 5
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["clips_kept"], summary["clips_rejected"], summary["pairs_written"]) == (12, 5, 48)
    assert result.summary == summary
