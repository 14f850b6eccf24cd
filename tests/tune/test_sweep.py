"""``conla sweep``: bad sweep configs fail before any Ray work, naming the key; presets and data
fractions sweep like keys; and a real 2-trial sweep (Tune over Ray Train on CPU) ends with one
parent MLflow run, a child run per trial and a results table, and a rerun restores instead of retraining."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from conla.config import ConfigError, build, load_config, read_yaml
from conla.tune import SweepConfig

REPO = Path(__file__).resolve().parents[2]
LOCAL_SWEEP = REPO / "configs" / "local" / "sweep.yaml"


def sweep(space, **extra) -> SweepConfig:
    return build(
        SweepConfig,
        {"base": str(REPO / "configs" / "local" / "stage1.yaml"), "space": space, **extra},
    )


@pytest.mark.parametrize(
    ("space", "extra", "message"),
    [
        ({"loss.actoin": {"grid": [0.5]}}, {}, r"space\.loss\.actoin=0\.5: unknown key 'loss\.actoin'"),
        ({"optim.lr": {"grid": []}}, {}, r"space\.optim\.lr\.grid: must be a non-empty list"),
        ({"loss.action": {"normal": [0, 1]}}, {}, r"space\.loss\.action: give exactly one of grid, choice"),
        ({"loss.action": {"grid": [1.0], "choice": [2.0]}}, {}, r"space\.loss\.action: give exactly one of"),
        (
            {"optim.lr": {"loguniform": [0.0, 0.1]}},
            {},
            r"space\.optim\.lr\.loguniform: both bounds must be > 0",
        ),
        ({"optim.lr": {"uniform": [0.1, 0.01]}}, {}, r"space\.optim\.lr\.uniform: low must be below high"),
        (
            {"loss.temperature": {"grid": [0.07, -1]}},
            {},
            r"space\.loss\.temperature=-1: loss\.temperature: must be > 0",
        ),
        ({"preset": {"grid": ["conla", "lapaa"]}}, {}, r"space\.preset: unknown preset 'lapaa'"),
        (
            {"data.fraction": {"grid": [0.1, 1.5]}},
            {},
            r"space\.data\.fraction\.grid: fractions must be in \(0, 1\]",
        ),
        ({"data.fraction": {"uniform": [0.1, 0.5]}}, {}, r"space\.data\.fraction: sweep fractions as a grid"),
        ({"output.dir": {"grid": ["a", "b"]}}, {}, r"space\.output\.dir: output\.\* is set by the sweep"),
        (
            {"loss.action": {"grid": [1.0]}},
            {"stage1": {"optim": {"stepz": 3}}},
            r"unknown key 'optim\.stepz'",
        ),
        ({"loss.action": {"grid": [1.0]}}, {"metric": "loss/msee"}, r"metric: 'loss/msee' is not reported"),
        # The study over seeds: a swept grid of seeds, summarizing an evaluation.
        (
            {"loss.action": {"grid": [1.0]}},
            {"seed_key": "data.seed", "evaluate": True},
            r"seed_key: 'data\.seed' is not a swept key \(swept: loss\.action\)",
        ),
        (
            {"data.seed": {"choice": [0, 1]}},
            {"seed_key": "data.seed", "evaluate": True},
            r"seed_key: space\.data\.seed must be a grid of seeds",
        ),
        ({"data.seed": {"grid": [0, 1]}}, {"seed_key": "data.seed"}, r"seed_key: .*set evaluate: true"),
        (
            {"data.seed": {"grid": [0, 1]}},
            {"evaluate_data": "/data/x"},
            r"evaluate_data: .*set evaluate: true",
        ),
        # A swept batch size that no longer divides by the workers: caught at its grid point.
        (
            {"optim.batch_size": {"grid": [16, 15]}},
            {},
            r"space\.optim\.batch_size=15: .*multiple of micro_batch_size",
        ),
    ],
)
def test_bad_sweep_configs_fail_before_ray(space, extra, message):
    with pytest.raises(ConfigError, match=message):
        sweep(space, **extra)


def test_bad_keys_fail_on_the_command_line_too():
    with pytest.raises(
        ConfigError,
        match=r"space\.loss\.visaul=0\.5: unknown key 'loss\.visaul'.*did you mean 'loss\.visual'",
    ):
        load_config(SweepConfig, LOCAL_SWEEP, ["space={loss.visaul: {grid: [0.5]}}"])
    with pytest.raises(ConfigError, match="stage1.output: set by the sweep"):
        load_config(SweepConfig, LOCAL_SWEEP, ["stage1.output.dir=/tmp/x"])
    with pytest.raises(ConfigError, match="config file 'nope.yaml' does not exist"):
        load_config(SweepConfig, LOCAL_SWEEP, ["base=nope.yaml"])


def test_every_shipped_sweep_config_builds():
    for path in (
        "local/sweep.yaml",
        "local/ablation.yaml",
        "sweep_data_fraction.yaml",
        "sweep_loss_weights.yaml",
    ):
        cfg = load_config(SweepConfig, REPO / "configs" / path)
        assert cfg.space, path


def test_preset_is_a_sweepable_key_with_the_same_budget():
    cfg = load_config(SweepConfig, REPO / "configs" / "local" / "ablation.yaml")
    trials = {p: cfg.trial_config({"preset": p}) for p in cfg.space["preset"]["grid"]}
    assert set(trials) == {"lapa", "action", "action_visual_noinv", "conla"}
    assert trials["lapa"].model.disentangle is False and trials["lapa"].loss.action == 0.0
    assert trials["action"].loss.action == 1.0 and trials["action"].loss.visual == 0.0
    assert trials["action_visual_noinv"].loss.visual_positive == "second_view"
    assert trials["conla"].loss.visual == 1.0 and trials["conla"].loss.visual_positive == "reverse"
    budgets = {
        (t.optim.steps, t.optim.batch_size, t.data.seed, t.data.dir, t.model.preset) for t in trials.values()
    }
    assert len(budgets) == 1  # only the variant differs
    # A base that sets a key the swept presets decide would silently win over them: refused.
    with pytest.raises(
        ConfigError, match=r"space\.preset: the base sets loss\.visual, which preset 'lapa' sets"
    ):
        load_config(SweepConfig, REPO / "configs" / "local" / "ablation.yaml", ["stage1.loss.visual=0.5"])


def test_fraction_subsets_are_the_hashed_nested_subsets_of_prepare(prepared, tmp_path):
    from conla.data.prepare import in_fraction
    from conla.tune.fraction import fraction_subset

    def clips(folder: Path) -> list[str]:
        return pq.read_table(folder / "pairs", columns=["clip_id"]).column("clip_id").to_pylist()

    full = clips(prepared)
    assert fraction_subset(prepared, 1.0, tmp_path) == Path(prepared).resolve()  # no copy of the whole
    half = fraction_subset(prepared, 0.5, tmp_path)
    quarter = fraction_subset(prepared, 0.25, tmp_path)
    assert sorted(clips(half)) == sorted(
        c for c in full if in_fraction(c, 0.5, 0)
    )  # every pair of a kept clip
    assert set(clips(quarter)) <= set(clips(half)) and 0 < len(set(clips(quarter))) < len(set(full))
    classes = json.loads((half / "classes.json").read_text())
    assert classes["num_classes"] == json.loads((Path(prepared) / "classes.json").read_text())["num_classes"]
    assert sum(c["pairs"] for c in classes["classes"]) == len(clips(half))
    stamp = (half / "subset.json").stat().st_mtime_ns
    assert (
        fraction_subset(prepared, 0.5, tmp_path) == half
        and (half / "subset.json").stat().st_mtime_ns == stamp
    )


def test_two_trial_sweep_parent_and_child_runs_results_and_restore(
    ray_cluster, prepared, tmp_path, tracking_uri
):
    from mlflow.tracking import MlflowClient

    from conla.tune import run_sweep

    out = tmp_path / "sweep"
    data = read_yaml(LOCAL_SWEEP)
    data["space"] = {"data.fraction": {"grid": [0.5, 1.0]}}  # the data-fraction path, end to end
    data["base"] = str(REPO / data["base"])
    cfg = load_config(
        SweepConfig,
        write_yaml(tmp_path / "sweep.yaml", data),
        [
            f"stage1.data.dir={prepared}",
            # One report a trial keeps the test short: each trial's worker group takes ~25 s to start.
            "stage1.optim.steps=10",
            "stage1.checkpoint.every=10",
            "stage1.loss.warmup_steps=5",
            f"output.dir={out}",
            f"tracking.uri={tracking_uri}",
            "tracking.experiment=sweep-tests",
        ],
    )
    result = run_sweep(cfg)

    assert [r["status"] for r in result.rows] == ["completed", "completed"]
    with result.table_csv.open() as f:
        table = list(csv.DictReader(f))
    assert [(r["trial"], float(r["data.fraction"]), int(r["step"])) for r in table] == [
        ("trial-000", 0.5, 10),
        ("trial-001", 1.0, 10),
    ]
    assert all(float(r["loss/mse"]) > 0 for r in table)
    md = result.table_md.read_text()
    assert md.count("| trial-00") == 2 and "| data.fraction |" in md
    assert result.plot.is_file() and result.plot.stat().st_size > 1000
    # The 0.5 trial trained on the hashed subset, the 1.0 trial on the prepared folder itself.
    data_dirs = [load_config_dir(out / "trials" / t) for t in ("trial-000", "trial-001")]
    assert data_dirs[0] == str(out / "data" / f"{Path(prepared).name}-fraction-0.5")
    assert data_dirs[1] == str(Path(prepared).resolve())

    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name("sweep-tests").experiment_id
    (parent,) = client.search_runs([experiment], filter_string="tags.`conla.job` = 'sweep'")
    children = client.search_runs(
        [experiment], filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'"
    )
    assert sorted(c.info.run_name for c in children) == ["sweep-sweep-trial-000", "sweep-sweep-trial-001"]
    assert all(c.info.status == "FINISHED" and c.data.tags["conla.job"] == "stage1" for c in children)
    by_name = {c.info.run_name: c for c in children}
    assert json.loads(by_name["sweep-sweep-trial-000"].data.tags["conla.sweep.values"]) == {
        "data.fraction": 0.5
    }
    assert client.get_metric_history(by_name["sweep-sweep-trial-001"].info.run_id, "loss/mse")
    assert parent.info.status == "FINISHED"
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id, "results")}
    assert artifacts == {"results/results.csv", "results/results.md", "results/results.png"}

    # The same sweep again, now with evaluate=true: Tune's experiment is restored, nothing is
    # retrained, and each finished trial's export is evaluated (one evaluate child run each).
    import dataclasses

    checkpoints = sorted(p.name for p in (out / "trials").rglob("state.json"))
    again = run_sweep(dataclasses.replace(cfg, evaluate=True))
    assert [r["metrics"]["loss/mse"] for r in again.rows] == [r["metrics"]["loss/mse"] for r in result.rows]
    assert sorted(p.name for p in (out / "trials").rglob("state.json")) == checkpoints
    runs = client.search_runs([experiment])
    assert len(runs) == 5 and sum(r.data.tags.get("conla.job") == "evaluate" for r in runs) == 2
    evaluation = (out / "evaluation.md").read_text()
    assert evaluation.count("| trial-00") == 2 and "class from Z_a" in evaluation
    assert all((out / "trials" / t / "evaluate" / "report.md").is_file() for t in ("trial-000", "trial-001"))


def load_config_dir(trial_dir: Path) -> str:
    return read_yaml(trial_dir / "config.yaml")["data"]["dir"]


def write_yaml(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path
