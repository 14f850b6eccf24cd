"""Security of what the jobs start and write.

- The local Ray cluster a job starts (``conla.ray_utils.ensure_ray``) runs no dashboard (no job API on
  :8265) and has Ray's token authentication on; nothing in the repository turns token auth off.
- No credential reaches a saved ``config.yaml``, MLflow params, tags or artifacts, Ray's logs or what
  a job prints: a real ``conla prepare`` runs with fake secrets in its environment and a
  ``tracking.uri`` holding ``user:password@``, and every byte it leaves behind is searched.

The HTTP endpoint's binding (127.0.0.1 by default) and its request checks are in tests/test_serve.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

from conla.config import RayConfig, Section, build, dump_yaml, redact
from conla.data.config import PrepareConfig
from conla.data.sample import dataset_section
from conla.tracking import Run, config_params

REPO = Path(__file__).resolve().parents[1]


def clean_env(**extra: str) -> dict[str, str]:
    """This environment without anything that points Ray or MLflow elsewhere or sets auth."""
    drop = ("RAY_ADDRESS", "RAY_AUTH_MODE", "RAY_JOB_CONFIG_JSON_ENV_VAR", "MLFLOW_TRACKING_URI")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    return {**env, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", **extra}


# ----------------------------------------------------------------------------- the local cluster

PROBE = """
import json, psutil, ray
from ray._raylet import AuthenticationMode, get_authentication_mode
from conla.config import RayConfig
from conla.ray_utils import ensure_ray

assert ensure_ray(RayConfig(num_cpus=1))
node = ray._private.worker.global_worker.node
me = psutil.Process()
listening, dashboards = [], []
for proc in [me, *me.children(recursive=True)]:
    try:
        command = " ".join(proc.cmdline())
        if proc.pid != me.pid and "dashboard/dashboard.py" in command:
            dashboards.append(command)
        for c in proc.net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                listening.append([c.laddr.ip, c.laddr.port, command[:120]])
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        pass
print("PROBE " + json.dumps({
    "webui_url": node.address_info.get("webui_url"),
    "token_auth": get_authentication_mode() == AuthenticationMode.TOKEN,
    "listening": listening,
    "dashboards": dashboards,
}))
ray.shutdown()
"""


def test_a_jobs_local_cluster_has_no_dashboard_and_token_auth_on():
    """What `conla <job>` starts without RAY_ADDRESS, in a fresh interpreter as a user runs it."""
    with tempfile.TemporaryDirectory(prefix="rs", dir="/tmp") as tmp:  # short: Ray's socket paths
        done = subprocess.run(
            [sys.executable, "-c", PROBE],
            cwd=tmp,
            env=clean_env(RAY_TMPDIR=tmp),
            capture_output=True,
            text=True,
            timeout=180,
        )
    assert done.returncode == 0, done.stderr[-3000:]
    found = re.search(r"^PROBE (.*)$", done.stdout, re.MULTILINE)
    assert found, done.stdout
    probe = json.loads(found.group(1))
    assert probe["webui_url"] == ""  # no dashboard, so no job-submission API to reach
    assert probe["token_auth"] is True  # Ray's own gRPC ports need the cluster token
    ports = {port for _, port, _ in probe["listening"]}
    assert 8265 not in ports, probe["listening"]
    # Ray 2.61 starts a dashboard process even without the dashboard: the usage-stats module alone, no
    # frontend, no job API (its one port serves Prometheus metrics behind the token). Nothing more.
    for command in probe["dashboards"]:
        assert "--modules-to-load=UsageStatsHead" in command and "--disable-frontend" in command, command


def test_ensure_ray_asks_for_no_dashboard(monkeypatch):
    import ray

    from conla.ray_utils import ensure_ray

    calls: list[dict] = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kwargs: calls.append(kwargs))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert ensure_ray(RayConfig(num_cpus=2))
    assert calls[-1]["address"] == "local" and calls[-1]["include_dashboard"] is False
    assert not any("auth" in key.lower() for key in calls[-1])  # Ray's default (token) is left alone


# Files that may name the setting: tests assert its absence; the docs say "Never set ...".
_AUTH_SETTING = re.compile(r"RAY_AUTH_MODE[\"'\]]*\s*[=:,]\s*[\"'`]?(\w+)")
_ALLOWED = re.compile(r"never set\W*$", re.IGNORECASE)


def _repo_text_files() -> list[Path]:
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    files = []
    for name in listed:
        path = REPO / name
        if name.startswith("tests/") or not path.is_file() or path.stat().st_size > 2_000_000:
            continue
        files.append(path)
    return files


def test_token_auth_is_never_turned_off_in_the_repo():
    offending = []
    checked = 0
    for path in _repo_text_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        checked += 1
        flat = " ".join(text.split())  # a phrase broken over lines reads as one
        for match in _AUTH_SETTING.finditer(flat):
            if match.group(1).lower() != "token" and not _ALLOWED.search(
                flat[max(0, match.start() - 30) : match.start()]
            ):
                offending.append(f"{path.relative_to(REPO)}: {flat[match.start() : match.end() + 20]!r}")
        if (
            re.search(r"auth_mode\W{0,3}\s*[=:]\s*[\"']?disabled", flat, re.IGNORECASE)
            and "RAY_AUTH_MODE" not in flat
        ):
            offending.append(f"{path.relative_to(REPO)}: auth_mode disabled")
        if path.suffix in (".yaml", ".yml"):
            for doc in yaml.safe_load_all(text):
                for options in _find_key(doc, "authOptions"):
                    if not isinstance(options, dict) or options.get("mode") != "token":
                        offending.append(f"{path.relative_to(REPO)}: authOptions {options!r}")
    assert checked > 50
    assert offending == []


def _find_key(node, key):
    if isinstance(node, dict):
        for k, v in node.items():
            if k == key:
                yield v
            yield from _find_key(v, key)
    elif isinstance(node, list):
        for v in node:
            yield from _find_key(v, key)


# ----------------------------------------------------------------------------- credentials


def test_a_uri_password_is_redacted_wherever_it_is_shown():
    uri = "https://alice:s3cr3t-pw@mlflow.example.com:5000/api"
    assert redact(uri) == "https://***@mlflow.example.com:5000/api"
    assert redact("postgresql://bob:pw@db:5432/mlflow") == "postgresql://***@db:5432/mlflow"
    assert redact("sqlite:////tmp/mlflow.db") == "sqlite:////tmp/mlflow.db"
    assert redact("put alice@example.com on the list") == "put alice@example.com on the list"
    cfg = build(PrepareConfig, {"dataset": {"format": "bridge", "root": "."}, "tracking": {"uri": uri}})
    assert "s3cr3t-pw" not in dump_yaml(cfg) and "https://***@mlflow.example.com" in dump_yaml(cfg)
    assert config_params(cfg)["tracking.uri"] == "https://***@mlflow.example.com:5000/api"
    assert "s3cr3t-pw" not in Run(object(), "r1", uri).describe()
    # A key named like a secret never has its value written; "num_tokens" is not such a key.
    assert "hunter2" not in dump_yaml(_SecretSection(api_key="hunter2"))
    assert "num_tokens: 4" in dump_yaml(_SecretSection(api_key="x"))


def test_print_config_shows_no_password(capsys):
    from conla.cli import main

    assert (
        main(
            [
                "prepare",
                "-c",
                str(REPO / "configs/local/prepare.yaml"),
                "tracking.uri=http://u:pw-123@h",
                "--print-config",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "pw-123" not in out and "uri: http://***@h" in out


@dataclasses.dataclass
class _SecretSection(Section):
    api_key: str = ""
    num_tokens: int = 4


def _leaks(root: Path, needles: dict[str, str]) -> list[str]:
    """'<file>: <secret name>' for every file under ``root`` whose bytes hold a secret."""
    found = []
    for path in root.rglob("*"):
        if path.is_file() and not path.is_symlink():
            data = path.read_bytes()
            found += [f"{path}: {name}" for name, value in needles.items() if value.encode() in data]
    return found


def test_a_real_job_writes_and_prints_no_credential(sample_dir, tmp_path):
    from mlflow.tracking import MlflowClient

    needles = {
        "AWS_SECRET_ACCESS_KEY": "aws-" + secrets.token_hex(12),
        "MLFLOW_TRACKING_PASSWORD": "mlflow-pw-" + secrets.token_hex(12),
        "HF_TOKEN": "hf_" + secrets.token_hex(12),
        "tracking.uri password": "uri-pw-" + secrets.token_hex(12),
    }
    db = tmp_path / "mlflow.db"
    with tempfile.TemporaryDirectory(prefix="rs", dir="/tmp") as ray_tmp:
        env = clean_env(
            MLFLOW_TRACKING_URI=f"sqlite:///{db}",
            AWS_SECRET_ACCESS_KEY=needles["AWS_SECRET_ACCESS_KEY"],
            MLFLOW_TRACKING_USERNAME="alice",
            MLFLOW_TRACKING_PASSWORD=needles["MLFLOW_TRACKING_PASSWORD"],
            HF_TOKEN=needles["HF_TOKEN"],
            RAY_TMPDIR=ray_tmp,
        )
        overrides = [f"dataset.{k}={v}" for k, v in dataset_section(sample_dir, "ssv2").items()]
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "conla.cli",
                "prepare",
                "-c",
                str(REPO / "configs/local/prepare.yaml"),
                *overrides,
                "dataset.max_clips=4",
                "decode.workers=1",
                f"output.dir={tmp_path / 'out'}",
                f"tracking.uri=https://alice:{needles['tracking.uri password']}@mlflow.invalid:5000",
                "tracking.experiment=security",
                "ray.num_cpus=2",
            ],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=400,
        )
        ray_logs = _leaks(Path(ray_tmp), needles)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-4000:]
    assert "prepared sample-ssv2" in done.stdout and f"sqlite:///{db}" in done.stdout
    assert [name for name, value in needles.items() if value in output] == []
    assert ray_logs == []

    out = tmp_path / "out"
    saved = (out / "config.yaml").read_text()
    assert "uri: https://***@mlflow.invalid:5000" in saved  # kept, with the password masked
    assert _leaks(out, needles) == []

    client = MlflowClient(f"sqlite:///{db}")
    experiment = client.get_experiment_by_name("security")
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.data.params["tracking.uri"] == "https://***@mlflow.invalid:5000"
    shown = json.dumps([run.data.params, run.data.tags, sorted(run.data.metrics)])
    assert [name for name, value in needles.items() if value in shown] == []
    artifacts = Path(client.download_artifacts(run.info.run_id, "", str(tmp_path / "artifacts")))
    assert {"config.yaml", "summary.json", "rejects.parquet"} <= {p.name for p in artifacts.iterdir()}
    assert _leaks(artifacts, needles) == []
    assert _leaks(tmp_path, needles) == []  # the MLflow database, its artifact store, anything else
