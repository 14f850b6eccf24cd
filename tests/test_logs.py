"""What a person reads: each training line once with its ETA, the known-harmless messages of
conla/logs.py gone, and ``--verbose`` giving them back. Through the real CLI, in subprocesses."""

from __future__ import annotations

import re
import sys

import yaml

from conla.logs import drop_lines
from tests.test_cli import conla

# Messages conla/logs.py filters, as they read when they are not filtered.
FILTERED = (
    "Failed to query Ray Train Controller actor state",
    "Exception in thread PlacementGroupCleanerMonitor",
    "is deprecated. Please use",  # torch.distributed's FutureWarnings, from DeepSpeed
    "exclude_resources` is deprecated",
    "built successfully",
    "Checkpoint successfully created",
    "Reporting training result",
    "Processing zero checkpoint",
)


def test_drop_lines_keeps_every_other_line(capsys):
    with drop_lines(re.compile(r"^DeepSpeed \S+ built successfully$")):
        print("DeepSpeed deepspeed.ops.comm.shm_op built successfully")
        print("step 10/10: mse 0.1")
        sys.stdout.write("no newline yet")
    assert capsys.readouterr().out == "step 10/10: mse 0.1\nno newline yet"


def test_a_training_line_shows_once_with_its_eta_and_no_known_noise(prepared, tmp_path):
    config = tmp_path / "stage1.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "model": {"preset": "debug"},
                "loss": {"warmup_steps": 5},
                "optim": {"steps": 10, "batch_size": 8, "lr": 3e-4},
                "data": {"dir": str(prepared)},
                "scaling": {"num_workers": 2, "cpus_per_worker": 0.5},
                "checkpoint": {"every": 10},
                "log": {"every": 5, "images_every": 0},
                "output": {"dir": str(tmp_path / "run")},
                "ray": {"num_cpus": 2},
            }
        )
    )
    done = conla("stage1", "-c", str(config), cwd=tmp_path, timeout=400)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-3000:]
    lines = [line for line in output.splitlines() if "step 10/10: mse" in line]
    assert len(lines) == 1, output[-3000:]
    assert re.search(r"steps?/s, ETA \d+s$|s/step, ETA \d+s$", lines[0]), lines[0]
    assert len([line for line in output.splitlines() if "step 5/10: mse" in line]) == 1
    for text in FILTERED:
        assert text not in output, f"{text!r} was not filtered:\n{output[-3000:]}"
    assert "stage 1 trained to step 10" in done.stdout
    assert re.search(r"MLflow run \w+ in sqlite:///\S+ \(experiment conla, run name stage1-run;", done.stdout)


def test_verbose_gives_the_filtered_messages_back(tmp_path):
    quiet = conla("generate-sample", str(tmp_path / "q"), "--clips", "1", "--layout", "ssv2", cwd=tmp_path)
    loud = conla(
        "generate-sample", str(tmp_path / "v"), "--clips", "1", "--layout", "ssv2", "--verbose", cwd=tmp_path
    )
    assert quiet.returncode == 0 and loud.returncode == 0, quiet.stderr + loud.stderr
    # OpenCV's FFmpeg backend, from C, on every WebM writer it opens (conla/data/sample.py mutes it).
    assert "is not supported with codec id" not in quiet.stderr
    assert "is not supported with codec id" in loud.stderr
