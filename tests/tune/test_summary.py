"""The study over seeds on hand-made rows: groups by the other swept keys, mean and sample standard
deviation (ddof=1) over the seeds that have each metric, the Markdown cells, the CSV and the plot;
and the evaluation table's columns read from ``conla evaluate`` metrics, tolerant of missing keys."""

from __future__ import annotations

import csv
import math
import statistics

from conla.tune.results import EVAL_COLUMNS, evaluation_values
from conla.tune.summary import Stat, plot_summary, stat_cell, summarize, write_summary

KEYS = ["preset", "data.seed"]
ROWS = [
    {"preset": "lapa", "data.seed": 0, "mse": 1.0, "nmi": 2.0},
    {"preset": "conla", "data.seed": 0, "mse": 3.0, "nmi": None},
    {"preset": "lapa", "data.seed": 1, "mse": 2.0, "nmi": None},  # this seed has no NMI
    {"preset": "lapa", "data.seed": 2, "mse": 4.0, "nmi": 4.0},
]


def test_mean_and_sample_std_per_group_over_the_seeds_that_have_the_metric():
    lapa, conla = summarize(ROWS, KEYS, "data.seed", ["mse", "nmi"])
    assert lapa.values == {"preset": "lapa"} and lapa.seeds == [0, 1, 2] and lapa.n == 3
    assert lapa.stats["mse"].mean == 7 / 3 and lapa.stats["mse"].n == 3
    assert math.isclose(
        lapa.stats["mse"].std, math.sqrt(((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2 + (4 - 7 / 3) ** 2) / 2)
    )
    assert lapa.stats["mse"].std == statistics.stdev([1.0, 2.0, 4.0])  # ddof=1
    assert lapa.stats["nmi"] == Stat(3.0, math.sqrt(2.0), 2)  # averaged over the two seeds that have it
    assert conla.values == {"preset": "conla"} and conla.n == 1
    assert conla.stats["mse"] == Stat(3.0, None, 1) and conla.stats["nmi"] is None
    # n per cell only where it differs from the row's n.
    assert stat_cell(lapa.stats["mse"], lapa.n) == "2.333 ± 1.5"
    assert stat_cell(lapa.stats["nmi"], lapa.n) == "3 ± 1.4 (n=2)"
    assert stat_cell(conla.stats["mse"], conla.n) == "3"
    assert stat_cell(None, 1) == "-"


def test_only_the_seed_swept_is_one_row_and_bools_and_nans_are_not_numbers():
    (group,) = summarize(
        [{"s": 0, "x": 1.0}, {"s": 1, "x": float("nan")}, {"s": 2, "x": True}, {"s": 3, "x": 3}],
        ["s"],
        "s",
        ["x"],
    )
    assert group.values == {} and group.n == 4 and group.stats["x"] == Stat(2.0, math.sqrt(2.0), 2)


def test_summary_files_and_plot(tmp_path):
    groups = summarize(ROWS, KEYS, "data.seed", ["mse", "nmi"])
    csv_path, md_path = write_summary(
        groups, KEYS, "data.seed", ["mse", "nmi"], tmp_path, "abl", "/data/heldout"
    )
    with csv_path.open() as f:
        table = list(csv.DictReader(f))
    assert [r["preset"] for r in table] == ["lapa", "conla"]
    lapa = table[0]
    assert (lapa["n"], lapa["seeds"], lapa["nmi n"]) == ("3", "0, 1, 2", "2")
    assert float(lapa["mse mean"]) == 7 / 3 and math.isclose(
        float(lapa["mse std"]), statistics.stdev([1, 2, 4])
    )
    assert table[1]["mse std"] == "" and table[1]["nmi mean"] == "" and table[1]["nmi n"] == "0"
    md = md_path.read_text()
    assert "| lapa | 3 | 0, 1, 2 | 2.333 ± 1.5 | 3 ± 1.4 (n=2) |" in md
    assert "| conla | 1 | 0 | 3 | - |" in md and "/data/heldout" in md
    png = plot_summary(groups, ["mse", "nmi", "absent"], "data.seed", tmp_path / "summary.png")
    assert png.stat().st_size > 1000


METRICS = {
    "data": {"dir": "/data/heldout", "pairs": 48},
    "codebook": {"perplexity": 5.5, "usage": 0.75, "codebook_size": 8, "distinct_sequences": 30},
    "clustering": {"sequence": {"nmi": 0.5, "nmi_adjusted": 0.2}},
    "probes": {"class_from_z_a": {"test_accuracy": 0.8}, "class_from_z_v": {"skipped": "lapa"}},
    "transplant": {"n": 48, "accuracy": 0.25, "lost": 0.125},
    "reconstruction": {
        "mse": 0.01,
        "copy_mse": 0.02,
        "reverse_code_agreement": {"sequence": 0.1, "n": 48},
        "direction": {"n": 48, "accuracy": 0.5, "lost": 0.25},
    },
}


def test_evaluation_columns_read_what_is_there_and_dash_the_rest():
    values = evaluation_values(METRICS)
    assert list(values) == [c.name for c in EVAL_COLUMNS]
    assert values["evaluated on"] == "/data/heldout"
    assert values["codes used"] == 6  # usage x codebook size
    assert values["transplant located"] == 0.875  # 1 - lost
    assert (values["recon. located"], values["recon. direction"]) == (0.75, 0.5)  # the transplant's ceiling
    assert values["reverse agreement"] == 0.1
    assert values["copy O_t MSE"] == 0.02 and values["mean-colour MSE"] is None
    assert values["class from Z_a"] == 0.8 and values["class from Z_v"] is None
    assert all(v is None for k, v in values.items() if "same" in k)  # no counterfactual measure
    skipped = evaluation_values(
        {**METRICS, "transplant": {"n": 0, "skipped": "one pair"}, "counterfactual": {"skipped": "no ids"}}
    )
    assert skipped["transplant located"] is None and skipped["transplant match"] is None


def test_counterfactual_columns_under_either_name():
    current = {
        "counterfactual": {
            "z_a": {"same_motion_other_scene": 0.9, "same_scene_other_motion": 0.2},
            "z_v": {"skipped": "no Z_v"},
            "codes": {"identical": {"same_motion_other_scene": 0.5, "same_scene_other_motion": 0.0}},
        }
    }
    values = evaluation_values(current)
    assert values["Z_a cos same motion"] == 0.9 and values["Z_a cos same scene"] == 0.2
    assert values["Z_v cos same motion"] is None
    assert values["same code, same motion"] == 0.5 and values["same code, same scene"] == 0.0
    older = {"counterfactual": {"z_a": {"same_motion": 0.7}, "codes": {"same_motion_code_share": 0.3}}}
    values = evaluation_values(older)
    assert values["Z_a cos same motion"] == 0.7 and values["same code, same motion"] == 0.3
