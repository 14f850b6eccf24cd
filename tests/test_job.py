"""The job skeleton (conla.job): check before any work, the output-folder policy, the saved config,
the MLflow run found again by its name; and the registry every command goes through."""

from __future__ import annotations

import dataclasses
import json

import pytest

from conla.config import ConfigError, OutputConfig, RayConfig, Section, TrackingConfig, build
from conla.job import Job, run_job
from conla.registry import JOBS


@dataclasses.dataclass
class EchoConfig(Section):
    text: str = "hello"
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)


def check_echo(cfg: EchoConfig) -> dict:
    if cfg.text == "bad":
        raise ConfigError("text: 'bad' is refused before any work")
    return {"length": len(cfg.text)}


def echo_body(ctx) -> dict:
    """Writes its output once; a leftover from an earlier run would make it fail."""
    target = ctx.out / "echo.json"
    assert not target.exists(), "the skeleton must remove the earlier output before the body runs"
    target.write_text(json.dumps({"text": ctx.cfg.text, **ctx.info}))
    ctx.run.log_metrics({"length": ctx.info["length"]})
    return {"run_id": ctx.run.run_id, "out": ctx.out}


ECHO = Job(
    name="echo",
    config=EchoConfig,
    check=check_echo,
    body=echo_body,
    help="test job",
    outputs=("echo.json",),
    holds="an echo",
    ray=False,
    describe=str,
)


def echo_config(tmp_path, **values) -> EchoConfig:
    data = {
        "output": {"dir": str(tmp_path / "out")},
        "tracking": {"uri": str(tmp_path / "mlflow.db"), "experiment": "job-test"},
    }
    return build(EchoConfig, {**data, **values})


def test_a_rerun_replaces_its_outputs_in_the_same_mlflow_run(tmp_path):
    cfg = echo_config(tmp_path)
    first = run_job(ECHO, cfg)
    second = run_job(ECHO, cfg)
    out = tmp_path / "out"
    assert json.loads((out / "echo.json").read_text()) == {"text": "hello", "length": 5}
    assert "text: hello" in (out / "config.yaml").read_text()
    assert first["run_id"] == second["run_id"]  # found again by its name: echo-out

    from mlflow.tracking import MlflowClient

    run = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").get_run(first["run_id"])
    assert run.info.run_name == "echo-out" and run.info.status == "FINISHED"
    assert run.data.tags["conla.job"] == "echo" and run.data.params["text"] == "hello"
    assert run.data.metrics["length"] == 5 and "seconds_total" in run.data.metrics


def test_overwrite_false_refuses_before_any_work(tmp_path):
    run_job(ECHO, echo_config(tmp_path))
    before = (tmp_path / "out" / "echo.json").read_text()
    with pytest.raises(ConfigError, match=r"already holds an echo; pass output.overwrite=true"):
        run_job(ECHO, echo_config(tmp_path, output={"dir": str(tmp_path / "out"), "overwrite": False}))
    assert (tmp_path / "out" / "echo.json").read_text() == before


def test_a_failed_check_writes_nothing(tmp_path):
    with pytest.raises(ConfigError, match="refused before any work"):
        run_job(ECHO, echo_config(tmp_path, text="bad"))
    assert not (tmp_path / "out").exists() and not (tmp_path / "mlflow.db").exists()


def test_a_failing_body_marks_the_run_failed(tmp_path):
    def broken(ctx):
        raise RuntimeError("the body broke")

    job = dataclasses.replace(ECHO, body=broken)
    with pytest.raises(RuntimeError, match="the body broke"):
        run_job(job, echo_config(tmp_path))
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    (run,) = client.search_runs([client.get_experiment_by_name("job-test").experiment_id])
    assert run.info.status == "FAILED"


def test_every_registered_job_is_a_cli_command():
    from conla.cli import build_parser

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices  # argparse keeps no public accessor
    assert set(JOBS) <= set(commands)
    for name, job in JOBS.items():
        assert job.name == name and job.help
        assert commands[name].description == job.help
