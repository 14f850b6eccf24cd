"""``ray job submit`` as a user runs it, against a real local head started with ``ray start --head``.

The head runs with token authentication on (never off), on free non-default ports, with its own short
``--temp-dir`` and its own token file (``RAY_AUTH_TOKEN_PATH``), so it touches neither ``~/.ray`` nor the
``/tmp/ray`` cluster that ``ray.init(address="local")`` in this pytest process (conftest ``ray_cluster``)
or other sessions on the machine use. It is stopped by signalling its own ``ray start --block`` process;
never with ``ray stop``, which kills every Ray process on the machine.

To test another entrypoint (``jobs/stage2.py``), add a :class:`JobCase` to ``JOBS``: its command after
``--``, the summary lines it prints, a check of what it writes, and the fixture giving its inputs.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv's bin: `ray` and `python` as the user has them
RAY = str(BIN / "ray")

HEAD_START_S = 90  # ray start + dashboard + job module ready
SUBMIT_TIMEOUT_S = 240  # one `ray job submit` (upload + job + log tail); a hang fails the test
CLI_TIMEOUT_S = 60  # other `ray job ...` calls
STOP_TIMEOUT_S = 30

# Env vars that would point a client or the head somewhere else; stripped, then set explicitly.
_FOREIGN_ENV = (
    "RAY_ADDRESS",
    "RAY_API_SERVER_ADDRESS",
    "RAY_AUTH_MODE",
    "RAY_AUTH_TOKEN",
    "RAY_AUTH_TOKEN_PATH",
    "RAY_JOB_CONFIG_JSON_ENV_VAR",
    "MLFLOW_TRACKING_URI",
)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which(RAY) is None, reason=f"no ray CLI at {RAY}"),
]


# ----------------------------------------------------------------------------- the jobs under test


@dataclass(frozen=True)
class JobCase:
    """One submitted job: its entrypoint (after ``--``), what its output must show, what it must write.

    ``{inputs}`` (the folder from the fixture named by ``inputs``) and ``{out}`` (an absolute, fresh
    output folder) are filled into ``entrypoint``, and ``{out}`` into ``output_lines``: regexes searched
    line by line (MULTILINE) in what ``ray job submit`` prints.
    """

    entrypoint: tuple[str, ...]
    output_lines: tuple[str, ...]
    check_outputs: Callable[[Path], None]
    inputs: str = "sample"  # a fixture returning a folder (for stage2: one with latent labels)
    runtime_env_json: dict | None = None


def _check_prepare_outputs(out: Path) -> None:
    assert sorted(out.glob("pairs/*.parquet")), f"no pairs/*.parquet under {out}: {sorted(out.rglob('*'))}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["clips_kept"] > 0, summary
    assert summary["pairs_written"] > 0, summary


PREPARE = JobCase(
    entrypoint=(
        "python",
        "jobs/prepare.py",
        "-c",
        "configs/local/prepare.yaml",
        # Absolute paths: the job runs in a temp copy of the working dir (sample_data/ is not uploaded).
        "dataset.root={inputs}/ssv2/videos",
        "dataset.labels={inputs}/ssv2/labels.json",
        "dataset.annotations={inputs}/ssv2/train.json",
        "output.dir={out}",
        "tracking.enabled=false",
    ),
    output_lines=(
        r"^prepared sample-ssv2 \(ssv2\) -> {out}$",
        r"^\s+clips seen 6, kept [1-9]\d*, rejected \d+$",
        r"^\s+pairs written [1-9]\d* ",
    ),
    check_outputs=_check_prepare_outputs,
)


def _check_stage2_outputs(out: Path) -> None:
    from conla.models.policy import ConLAPolicy

    policy = ConLAPolicy.from_pretrained(out / "export")
    assert policy.spec.head == "latent" and policy.spec.num_tokens == 4
    assert json.loads((out / "eval.json").read_text())["train"]["rows"] > 0


STAGE2 = JobCase(
    entrypoint=(
        "python",
        "jobs/stage2.py",
        "-c",
        "configs/local/stage2.yaml",
        "data.dir={inputs}",
        "output.dir={out}",
        "optim.steps=4",
        "optim.batch_size=4",
        "checkpoint.every=4",
        "log.every=2",
        "tracking.enabled=false",
    ),
    output_lines=(
        r"^stage 2 trained to step 4 \(autoregressive decoding\) -> {out}$",
        r"^\s+export {out}/export ",
    ),
    check_outputs=_check_stage2_outputs,
    inputs="latents",  # the session fixture in tests/conftest.py: the prepared sample's latent labels
)

JOBS = [pytest.param(PREPARE, id="prepare"), pytest.param(STAGE2, id="stage2")]


# ----------------------------------------------------------------------------- the head


def _free_ports(n: int) -> list[int]:
    """n distinct ports free right now on every interface (held together so they differ)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _base_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _FOREIGN_ENV}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    return env


@dataclass
class Head:
    proc: subprocess.Popen
    temp_dir: Path
    token_file: Path
    log: Path
    gcs_port: int
    dashboard_port: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.dashboard_port}"

    def client_env(self) -> dict[str, str]:
        """A user's shell: RAY_AUTH_MODE=token, the token in a file (here a per-test one)."""
        return {**_base_env(), "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(self.token_file)}

    def log_tail(self, n: int = 4000) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return "(no head log)"

    def get(self, path: str, token: str | None) -> tuple[int, str]:
        req = urllib.request.Request(self.url + path)
        if token is not None:
            req.add_header("Authorization", f"Bearer {token}")
        try:
            with urllib.request.urlopen(req, timeout=10) as resp:
                return resp.status, resp.read().decode()
        except urllib.error.HTTPError as err:
            return err.code, err.read().decode(errors="replace")

    def jobs(self) -> list[dict]:
        status, body = self.get("/api/jobs/", self.token_file.read_text())
        assert status == 200, (status, body)
        return json.loads(body)


def _our_processes(pgid: int, temp_dir: Path) -> list[int]:
    """PIDs left by the head: in its process group, or naming its (unique) temp dir on the command line."""
    if not sys.platform.startswith("linux"):
        try:
            os.killpg(pgid, 0)
            return [pgid]
        except (ProcessLookupError, PermissionError):
            return []
    found = []
    marker = str(temp_dir).encode()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[-1].split()  # after "pid (comm)": state ppid pgrp ...
        if fields[0] == "Z":
            continue
        if int(fields[2]) == pgid or marker in cmdline:
            found.append(int(entry.name))
    return found


def _stop(head: Head) -> list[int]:
    """Stop the head by signalling its own `ray start --block` (it tears down what it started).
    Returns the PIDs that were still left (and then killed)."""
    pgid = head.proc.pid  # start_new_session: the ray start process leads its own group
    if head.proc.poll() is None:
        head.proc.send_signal(signal.SIGTERM)
        try:
            head.proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            head.proc.kill()
            head.proc.wait(timeout=10)
    deadline = time.monotonic() + 10
    left = _our_processes(pgid, head.temp_dir)
    while left and time.monotonic() < deadline:
        time.sleep(0.5)
        left = _our_processes(pgid, head.temp_dir)
    for pid in left:  # only PIDs this head started
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    return left


def _start_head(temp_dir: Path, token_file: Path) -> tuple[Head, bool]:
    """`ray start --head --block` on free ports. Waits until its job API answers (with the token):
    ready; or until it exits or HEAD_START_S pass: not ready (the caller stops it and says why)."""
    ports = _free_ports(9)
    gcs, dash, client, node_mgr, obj_mgr, agent_http, agent_grpc, rt_env, metrics = ports
    env = {
        **_base_env(),
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN_PATH": str(token_file),
        # SIGTERM otherwise drains the node for up to 30 s before it stops.
        "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
    }
    cmd = [
        RAY, "start", "--head", "--block",
        f"--port={gcs}",
        "--dashboard-host=127.0.0.1",
        f"--dashboard-port={dash}",
        f"--ray-client-server-port={client}",
        f"--node-manager-port={node_mgr}",
        f"--object-manager-port={obj_mgr}",
        f"--dashboard-agent-listen-port={agent_http}",
        f"--dashboard-agent-grpc-port={agent_grpc}",
        f"--runtime-env-agent-port={rt_env}",
        f"--metrics-export-port={metrics}",
        "--min-worker-port=0", "--max-worker-port=0",  # workers on OS-chosen ports, not 10002-19999
        "--num-cpus=2",
        "--disable-usage-stats",
        f"--temp-dir={temp_dir}",
    ]  # fmt: skip
    log = temp_dir / f"head-{gcs}.log"
    with open(log, "wb") as log_file:
        proc = subprocess.Popen(
            cmd, cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True
        )
    h = Head(proc, temp_dir, token_file, log, gcs, dash)
    deadline = time.monotonic() + HEAD_START_S
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if h.get("/api/jobs/", token_file.read_text())[0] == 200:
                return h, True
        except OSError:
            pass
        time.sleep(1)
    return h, False


@pytest.fixture(scope="module")
def head():
    """A real local head: `ray start --head --block`, token auth on, free ports, its own temp dir."""
    pytest.importorskip("ray._private.authentication.authentication_token_setup", reason="no token auth")
    # Short absolute path: Ray's Unix sockets live under it (~107-character limit).
    temp_dir = Path(tempfile.mkdtemp(prefix="rjs", dir="/tmp"))
    token_file = temp_dir / "auth_token"
    token_file.write_text(secrets.token_hex(32))  # same form as `ray get-auth-token --generate`
    token_file.chmod(0o600)
    home_token = Path.home() / ".ray" / "auth_token"
    home_token_before = home_token.read_bytes() if home_token.exists() else None
    left: list[int] = []
    h = None
    try:
        for attempt in (1, 2):
            h, ready = _start_head(temp_dir, token_file)
            if h.proc.poll() is None or attempt == 2:
                break
            left += _stop(h)  # exited at once (a port taken meanwhile?): once more on fresh ports
        if h.proc.poll() is not None:
            pytest.fail(f"ray start exited with {h.proc.returncode}:\n{h.log_tail()}")
        if not ready:
            pytest.fail(f"the head's job API did not answer within {HEAD_START_S} s:\n{h.log_tail()}")
        yield h
    finally:
        if h is not None:
            left += _stop(h)
        shutil.rmtree(temp_dir, ignore_errors=True)
        if home_token_before is not None:
            assert home_token.read_bytes() == home_token_before, "~/.ray/auth_token was changed"
    assert not left, f"ray start left processes behind (killed): {left}"


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    from conla.data.sample import generate_sample

    out = tmp_path_factory.mktemp("job-sample")
    generate_sample(out, clips=6, seed=0, video_size=(96, 72), bridge=False)
    return out


def _submit(head: Head, case: JobCase, inputs: Path, out: Path) -> subprocess.CompletedProcess:
    args = [a.format(inputs=inputs, out=out) for a in case.entrypoint]
    cmd = [RAY, "job", "submit", "--address", head.url, "--working-dir", "."]
    if case.runtime_env_json is not None:
        cmd += ["--runtime-env-json", json.dumps(case.runtime_env_json)]
    return subprocess.run(
        [*cmd, "--", *args],
        cwd=REPO,
        env=head.client_env(),
        capture_output=True,
        text=True,
        timeout=SUBMIT_TIMEOUT_S,
    )


def _submission_id(output: str) -> str:
    found = re.search(r"Job '(raysubmit_\w+)' submitted successfully", output)
    assert found, f"no submission id in the output:\n{output[-4000:]}"
    return found.group(1)


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("case", JOBS)
def test_ray_job_submit_runs_the_job_on_the_head(head, request, tmp_path, case):
    out = tmp_path / "out"
    done = _submit(head, case, request.getfixturevalue(case.inputs), out)
    output = done.stdout + done.stderr
    assert done.returncode == 0, f"ray job submit exited {done.returncode}:\n{output[-6000:]}"
    sub_id = _submission_id(output)
    assert f"Job '{sub_id}' succeeded" in output, output[-4000:]
    for pattern in case.output_lines:
        regex = pattern.replace("{out}", re.escape(str(out)))
        assert re.search(regex, output, re.MULTILINE), f"{regex!r} not in the output:\n{output[-6000:]}"
    case.check_outputs(out)

    # The job's driver connected to this head's GCS (RAY_ADDRESS from the job supervisor), not to a
    # private local cluster: the head knows its driver.
    job = next(j for j in head.jobs() if j["submission_id"] == sub_id)
    assert job["status"] == "SUCCEEDED", job
    assert job["driver_info"] is not None and job["job_id"], job
    assert job["driver_exit_code"] == 0, job

    # The upload is the repo without what .gitignore lists (.venv, outputs/, mlflow.db, ...): small.
    pkg = job["runtime_env"]["working_dir"].removeprefix("gcs://").removesuffix(".zip")
    copy = head.temp_dir / "session_latest" / "runtime_resources" / "working_dir_files" / pkg
    assert (copy / "jobs").is_dir() and (copy / "conla").is_dir()
    for ignored in (".venv", ".git", "outputs", "mlflow.db", "mlruns", "sample_data", "runs"):
        assert not (copy / ignored).exists(), f"{ignored} was uploaded with --working-dir ."
    size = sum(p.stat().st_size for p in copy.rglob("*") if p.is_file())
    assert size < 20 * 2**20, f"working_dir upload is {size / 2**20:.1f} MiB"


def test_mlflow_uri_through_runtime_env_json(head, sample, tmp_path):
    db = tmp_path / "mlflow.db"
    case = JobCase(
        entrypoint=tuple(a for a in PREPARE.entrypoint if a != "tracking.enabled=false"),
        output_lines=(),
        check_outputs=_check_prepare_outputs,
        runtime_env_json={"env_vars": {"MLFLOW_TRACKING_URI": f"sqlite:///{db}"}},
    )
    out = tmp_path / "out"
    done = _submit(head, case, sample, out)
    output = done.stdout + done.stderr
    assert done.returncode == 0, f"ray job submit exited {done.returncode}:\n{output[-6000:]}"
    assert re.search(rf"MLflow run \w+ in {re.escape(f'sqlite:///{db}')}", output), output[-4000:]
    assert db.is_file()
    case.check_outputs(out)


def _job_list(head, env: dict[str, str]) -> tuple[int, str]:
    done = subprocess.run(
        [RAY, "job", "list", "--address", head.url],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=CLI_TIMEOUT_S,
    )
    return done.returncode, (done.stdout + done.stderr)[-4000:]


def test_client_without_the_token_is_refused(head, tmp_path):
    env = {k: v for k, v in head.client_env().items() if not k.startswith("RAY_AUTH")}
    # An empty home: Ray 2.61 writes ~/.ray/auth_token at any local ray.init (this test session's
    # cluster too), and the CLI sends that file when nothing else names a token.
    env["HOME"] = str(tmp_path)
    rc, output = _job_list(head, env)
    assert rc != 0, output
    # Ray 2.60: the head answers "Authentication required"; 2.61's client refuses before it asks,
    # saying where the token goes (`ray get-auth-token`).
    assert "Authentication required" in output or "ray get-auth-token" in output, output

    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text(secrets.token_hex(32))  # another cluster's token
    rc, output = _job_list(head, env)
    assert rc != 0, output
    assert "Invalid authentication token" in output, output

    assert head.get("/api/jobs/", None)[0] == 401  # no Authorization header
    assert head.get("/api/jobs/", secrets.token_hex(32))[0] == 403  # someone else's token
    assert head.get("/api/jobs/", head.token_file.read_text())[0] == 200

    rc, output = _job_list(head, head.client_env())
    assert rc == 0, output


def test_head_does_not_capture_local_ray_init(head):
    """`ray start` records its address in its own --temp-dir, and address="local" (conftest, ensure_ray
    without RAY_ADDRESS) always starts a fresh cluster anyway."""
    recorded = (head.temp_dir / "ray_current_cluster").read_text().strip()
    assert recorded.endswith(f":{head.gcs_port}"), recorded
    default = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    if default.exists():
        assert not default.read_text().strip().endswith(f":{head.gcs_port}")

    code = (
        "import ray; from conla.config import RayConfig; from conla.ray_utils import ensure_ray; "
        "assert ensure_ray(RayConfig(num_cpus=1)); "
        "print('GCS', ray.get_runtime_context().gcs_address, int(ray.cluster_resources()['CPU']))"
    )
    env = {**head.client_env(), "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    found = re.search(r"^GCS (\S+) (\d+)$", done.stdout, re.MULTILINE)
    assert found, done.stdout
    assert not found.group(1).endswith(f":{head.gcs_port}"), found.group(1)
    assert found.group(2) == "1"  # its own 1-CPU cluster, not the 2-CPU head
