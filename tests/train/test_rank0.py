"""Rank 0's progress: the rate and ETA a person reads, and which logging steps print a line."""

from __future__ import annotations

from pathlib import Path

import pytest

from conla.config import ConfigError, load_config
from conla.train.config import Stage1Config
from conla.train.policy_config import Stage3Config
from conla.train.rank0 import Progress, format_duration, format_rate

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "local"


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(0, "0s"), (0.4, "0s"), (45, "45s"), (59.6, "1m00s"), (470, "7m50s"), (3600, "1h00m"), (7380, "2h03m")],
)
def test_durations_read_as_hours_minutes_seconds(seconds, text):
    assert format_duration(seconds) == text


def test_rate_and_eta_from_the_steps_done_so_far():
    assert format_rate(200, 16.26, 5800) == "12.3 steps/s, ETA 7m52s"  # 5800 / 12.30 = 471.5 s
    assert format_rate(4, 10.0, 6) == "2.5 s/step, ETA 15s"  # slower than a step a second
    assert format_rate(0, 0.0, 10) == "ETA unknown"


def test_off_a_terminal_lines_come_every_print_every_steps_and_at_the_end():
    progress = Progress("stage 1", start=0, total=30, print_every=20)
    assert progress.line(10, "step 10/30: mse 0.1") is None
    assert progress.line(20, "step 20/30: mse 0.1").startswith("step 20/30: mse 0.1; ")
    assert "ETA" in progress.line(30, "step 30/30: mse 0.1")
    # A warning under a skipped line still shows.
    assert progress.line(10, "step 10/30: mse 0.1\nWARNING: collapsed") == "WARNING: collapsed"


def test_a_resumed_run_counts_its_rate_from_where_it_resumed():
    progress = Progress("stage 1", start=90, total=100)
    progress._t0 -= 5.0  # 10 steps in 5 s since the resume
    assert progress.line(100, "step 100/100").endswith("; 2.0 steps/s, ETA 0s")


@pytest.mark.parametrize(("cls", "name"), [(Stage1Config, "stage1.yaml"), (Stage3Config, "stage3.yaml")])
def test_print_every_must_fall_on_logging_steps(cls, name):
    assert load_config(cls, CONFIGS / name, ["log.every=10", "log.print_every=50"]).log.print_every == 50
    with pytest.raises(ConfigError, match=r"print_every: 0 or a multiple of log.every \(10\), got 25"):
        load_config(cls, CONFIGS / name, ["log.every=10", "log.print_every=25"])
