"""``conla table1``: its config fails before any work, and its table is built from the steps' records."""

from __future__ import annotations

from pathlib import Path

import pytest

from conla.config import ConfigError, build
from conla.table1 import Table1Config, check_table1, table_rows, write_table

REPO = Path(__file__).resolve().parents[1]


def test_the_shipped_config_builds_and_names_its_rows():
    import yaml

    data = yaml.safe_load((REPO / "configs/study/table1_pickcube.yaml").read_text())
    cfg = build(Table1Config, data)
    assert cfg.policies() == ["lapa", "conla", "scratch", "bc"]
    assert cfg.stage3_config("scratch").init.from_ is None
    assert cfg.stage3_config("conla").init.from_.endswith("stage2-conla/export")
    sim = cfg.simulate_config("bc")
    assert sim.init.from_.endswith("bc/export") and sim.env.show_goal and sim.tasks[0].episodes == 24


@pytest.mark.parametrize(
    "data, message",
    [
        ({"demos": "d", "stage1": {"Bad Name": "x"}, "human_data": "h"}, "lowercase name"),
        ({"demos": "d", "stage1": {"bc": "x"}, "human_data": "h"}, "not scratch or bc"),
        ({"demos": "d", "stage1": {"lapa": "x"}}, "human_data"),
        ({"stage1": {}}, "demos"),
        ({"demos": "d", "scratch": False, "bc": {"enabled": False}}, "nothing to compare"),
    ],
)
def test_bad_configs_fail_naming_the_key(data, message):
    with pytest.raises(ConfigError, match=message):
        build(Table1Config, data)


def test_a_missing_stage1_export_fails_at_the_check(tmp_path):
    cfg = build(Table1Config, {"stage1": {"lapa": str(tmp_path / "nope")}, "human_data": "h", "demos": "d"})
    with pytest.raises(ConfigError, match="stage1.lapa"):
        check_table1(cfg)


def test_a_demos_folder_without_pairs_fails_at_the_check_naming_the_key(tmp_path, lam_export):
    cfg = build(
        Table1Config, {"stage1": {"lapa": str(lam_export)}, "human_data": "h", "demos": str(tmp_path)}
    )
    with pytest.raises(ConfigError, match=r"^human_data: 'h' holds no pairs"):
        check_table1(cfg)


def test_the_table_puts_success_beside_the_offline_measures(tmp_path):
    cfg = build(
        Table1Config, {"stage1": {"conla": "x"}, "human_data": "h", "demos": "d", "bc": {"enabled": False}}
    )
    sim = {"tasks": [{"task": "PickCube-v1", "episodes": 24, "success_rate": 0.125, "grasp_rate": 0.5}]}
    steps = {
        "stage2-conla": {"evaluation": {"val": {"token_accuracy": 0.4}}},
        "stage3-conla": {"evaluation": {"val": {"l1": 0.009, "token_accuracy": 0.2}, "train": {}}},
        "stage3-scratch": {"evaluation": {"val": {"l1": 0.010}, "train": {}}},
        "sim-conla": sim,
        "sim-scratch": {"tasks": [{**sim["tasks"][0], "success_rate": 0.0}]},
    }
    rows = table_rows(cfg, steps)
    assert [(r["policy"], r["success"]) for r in rows] == [("conla", 0.125), ("scratch", 0.0)]
    assert rows[0]["stage-2 val token accuracy"] == 0.4 and rows[1]["stage-2 val token accuracy"] is None
    write_table(cfg, tmp_path, rows)
    table = (tmp_path / "table1.md").read_text()
    assert "| conla | 24 | 0.125 | - | 0.500 |" in table and "| scratch | 24 | 0.000 |" in table
    assert (tmp_path / "table1.csv").read_text().count("\n") == 3
