"""Offline checks of the cluster files: ``cluster/`` (launcher config, KubeRay manifests, runtime env,
Dockerfile) and the commands in ``docs/cluster.md``.

Nothing here starts a cluster. The files must parse, carry the fields ``ray up`` and the ``ray.io/v1``
CRDs need, name jobs and configs that exist and load (with the overrides they pass), give each stage
the GPUs and CPUs its config asks for, keep token auth on and the dashboard on 127.0.0.1 (or say in a
comment why not), and hold nothing that looks like a credential.
"""

from __future__ import annotations

import fnmatch
import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
CLUSTER = REPO / "cluster"
LAUNCHER = CLUSTER / "ray-cluster.yaml"
RUNTIME_ENV = CLUSTER / "runtime_env.yaml"
KUBERAY = CLUSTER / "kuberay"
DOC = REPO / "docs" / "cluster.md"

YAML_FILES = sorted([*CLUSTER.rglob("*.yaml"), *CLUSTER.rglob("*.yml")])
KUBERAY_FILES = sorted(KUBERAY.glob("*.yaml"))
SCANNED_FILES = sorted(p for p in CLUSTER.rglob("*") if p.is_file() and "__pycache__" not in p.parts) + [DOC]

# The env vars every job needs on a cluster (cluster/runtime_env.yaml and every RayJob).
REQUIRED_ENV = {"DS_ACCELERATOR", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"}
# Config keys that hold a path: on a cluster they must be absolute (the job runs in a temporary copy).
PATH_KEYS = re.compile(
    r"^(data\.dir|output\.dir|init\.from|model\.pretrained|dataset\.(root|labels|annotations|manifest))$"
)
SUBMISSION_MODES = {"K8sJobMode", "HTTPMode", "InteractiveMode", "SidecarMode"}
DNS_1123 = re.compile(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")


def load_docs(path: Path) -> list[Any]:
    return [d for d in yaml.safe_load_all(path.read_text(encoding="utf-8")) if d is not None]


def load_one(path: Path) -> dict:
    docs = load_docs(path)
    assert len(docs) == 1 and isinstance(docs[0], dict), f"{path.name}: expected one YAML mapping"
    return docs[0]


def rel(path: Path) -> str:
    return str(path.relative_to(REPO))


# ----------------------------------------------------------------------------- job commands


def parse_job_command(command: str) -> tuple[str, str, list[str]]:
    """(jobs/X.py, configs/Y.yaml, overrides) of a ``python [...]jobs/X.py -c [...]configs/Y.yaml k=v``
    command; the script and config may carry a prefix (the image's /home/ray/conla/)."""
    tokens = shlex.split(command)
    starts = [i for i, t in enumerate(tokens) if Path(t).name.startswith("python")]
    assert starts, f"no python command in {command!r}"
    tokens = tokens[starts[0] + 1 :]
    script = re.search(r"(?:^|/)(jobs/[\w-]+\.py)$", tokens[0])
    assert script, f"{tokens[0]!r} is not a jobs/*.py script"
    assert "-c" in tokens, f"no -c CONFIG in {command!r}"
    config_arg = tokens[tokens.index("-c") + 1]
    config = re.search(r"(?:^|/)(configs/[\w./-]+\.ya?ml)$", config_arg)
    assert config, f"{config_arg!r} is not a configs/*.yaml file"
    overrides = [t for t in tokens[tokens.index("-c") + 2 :] if "=" in t and not t.startswith("-")]
    return script.group(1), config.group(1), overrides


def job_config(command: str):
    """Load the command's config exactly as the job will: the job's config class, the YAML file, the
    overrides. Returns (command name, config)."""
    from conla.registry import JOBS

    script, config, overrides = parse_job_command(command)
    assert (REPO / script).is_file(), f"{script} does not exist"
    assert (REPO / config).is_file(), f"{config} does not exist"
    called = re.search(r'job_main\(\s*"([\w-]+)"', (REPO / script).read_text(encoding="utf-8"))
    assert called, f"{script} does not call conla.cli.job_main(JOB)"
    name = called.group(1)
    assert name in JOBS, f"{script} runs `conla {name}`, which is not a job of conla.registry.JOBS"
    cfg = JOBS[name].load_config(str(REPO / config), overrides)
    for item in overrides:
        key, value = item.split("=", 1)
        if PATH_KEYS.match(key) and value not in ("null", "none", "None", ""):
            assert value.startswith(("/", "s3://", "gs://", "abfs://")), (
                f"{key}={value}: give an absolute path on shared storage or an object-store URI"
            )
    return name, cfg


def doc_commands() -> list[str]:
    """The logical lines (backslash continuations joined) of the bash blocks of docs/cluster.md."""
    blocks = re.findall(r"```bash\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    lines = []
    for block in blocks:
        lines.extend(line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip())
    return lines


def doc_job_commands() -> list[str]:
    return [line for line in doc_commands() if re.search(r"python \S*jobs/[\w-]+\.py -c", line)]


# ----------------------------------------------------------------------------- credential scan

SECRET_WORD = r"(?:passw(?:or)?d|token|secret|api[_-]?key|access[_-]?key|credential)"
# A key that names or points at a secret instead of holding one.
REFERENCE_SUFFIX = re.compile(r"(?i)(name|ref|path|file|mode|s)$")
CREDENTIAL_PATTERNS = {
    "an AWS access key id": re.compile(r"\b(?:AKIA|ASIA)[0-9A-Z]{16}\b"),
    "an AWS secret access key": re.compile(r"(?i)aws_secret_access_key\s*[:=]\s*['\"]?[A-Za-z0-9/+]{20,}"),
    "a private key": re.compile(r"-----BEGIN [A-Z ]*PRIVATE KEY-----"),
    "a password value": re.compile(r"(?i)passw(?:or)?d\w*\s*[:=]\s*['\"]?(?!\.\.\.|[<$({])[^\s'\"]+"),
    "a token or secret value": re.compile(
        r"(?i)(?:token|secret|api[_-]?key|access[_-]?key)(?!name|ref|keyref|_?path|_?file|s\b)\w*"
        r"\s*[:=]\s*['\"]?[A-Za-z0-9_\-./+=]{16,}"
    ),
    "a bearer token": re.compile(r"(?i)bearer\s+[A-Za-z0-9\-_.=]{16,}"),
    "a hex token (Ray tokens are 32 hex digits)": re.compile(r"\b[0-9a-fA-F]{32,}\b"),
    "credentials in a URL": re.compile(r"[a-z][a-z0-9+.-]*://[^/\s:@'\"]+:[^/\s@'\"]+@"),
}


def scan_text(text: str) -> list[str]:
    return [
        f"{what}: {m.group(0)[:12]}..."
        for what, pattern in CREDENTIAL_PATTERNS.items()
        for m in pattern.finditer(text)
    ]


def scan_yaml(node: Any, where: str = "") -> list[str]:
    """Literal values under secret-like keys, literal env values of secret-like env vars, and
    Kubernetes Secrets with data in them."""
    found = []
    if isinstance(node, dict):
        if node.get("kind") == "Secret" and (node.get("data") or node.get("stringData")):
            found.append(f"{where}: a Kubernetes Secret with its data in the file")
        name = node.get("name")
        if isinstance(name, str) and re.search(SECRET_WORD, name, re.I) and "value" in node:
            found.append(f"{where}: env var {name} has a literal value (use valueFrom / envFrom)")
        for key, value in node.items():
            key_s = str(key)
            if (
                re.search(SECRET_WORD, key_s, re.I)
                and "/" not in key_s  # a file path (launcher file_mounts), not a key
                and not REFERENCE_SUFFIX.search(key_s)
                and isinstance(value, str | int)
                and str(value).strip()
            ):
                found.append(f"{where}.{key_s}: a literal value under a secret-like key")
            found.extend(scan_yaml(value, f"{where}.{key_s}"))
    elif isinstance(node, list):
        for i, item in enumerate(node):
            found.extend(scan_yaml(item, f"{where}[{i}]"))
    return found


# ----------------------------------------------------------------------------- small helpers


def all_strings(node: Any) -> list[str]:
    if isinstance(node, dict):
        return [s for k, v in node.items() for s in [str(k), *all_strings(v)]]
    if isinstance(node, list):
        return [s for item in node for s in all_strings(item)]
    return [node] if isinstance(node, str) else []


def cpu_quantity(value: Any) -> float:
    text = str(value)
    return float(text[:-1]) / 1000 if text.endswith("m") else float(text)


def rsync_excluded(path: str, patterns: list[str]) -> bool:
    """Whether rsync's --exclude patterns skip ``path`` (a pattern without / matches any component)."""
    parts = path.split("/")
    for pattern in patterns:
        p = pattern.rstrip("/")
        if "/" in p.lstrip("*/"):
            if fnmatch.fnmatch(path, p.replace("**/", "*").lstrip("/")):
                return True
        elif any(fnmatch.fnmatch(part, p.lstrip("*/") or p) for part in parts):
            return True
    return False


def ray_containers(pod_template: dict) -> list[dict]:
    return pod_template["spec"]["containers"]


def cluster_spec(doc: dict) -> dict | None:
    if doc["kind"] == "RayService":
        return doc["spec"].get("rayClusterConfig")
    return doc["spec"] if doc["kind"] == "RayCluster" else doc["spec"].get("rayClusterSpec")


def kuberay_docs() -> list[tuple[Path, dict]]:
    return [(path, doc) for path in KUBERAY_FILES for doc in load_docs(path)]


def rayjobs() -> list[tuple[Path, dict]]:
    return [(path, doc) for path, doc in kuberay_docs() if doc.get("kind") == "RayJob"]


# ----------------------------------------------------------------------------- every file


def test_the_cluster_files_exist():
    for path in (LAUNCHER, RUNTIME_ENV, KUBERAY / "raycluster.yaml", DOC, CLUSTER / "Dockerfile"):
        assert path.is_file(), f"{rel(path)} is missing"
    kinds = sorted(doc["kind"] for _, doc in kuberay_docs())
    assert kinds.count("RayCluster") >= 1 and kinds.count("RayJob") >= 2, kinds


@pytest.mark.parametrize("path", YAML_FILES, ids=rel)
def test_every_yaml_file_parses(path):
    docs = load_docs(path)
    assert docs and all(isinstance(d, dict) for d in docs), f"{rel(path)}: every document is a mapping"


@pytest.mark.parametrize("path", SCANNED_FILES, ids=rel)
def test_no_file_holds_a_credential(path):
    text = path.read_text(encoding="utf-8")
    found = scan_text(text)
    if path.suffix in (".yaml", ".yml"):
        for i, doc in enumerate(load_docs(path)):
            found.extend(scan_yaml(doc, f"doc{i}"))
            for key in ("runtimeEnvYAML",):  # YAML inside YAML
                inner = (doc.get("spec") or {}).get(key)
                if inner:
                    found.extend(scan_yaml(yaml.safe_load(inner), f"doc{i}.spec.{key}"))
    assert not found, f"{rel(path)} looks like it holds credentials: {found}"


def test_the_credential_scan_catches_what_it_should():
    """The scanner itself: known bad shapes are caught, the references these files use are not."""
    key_id = "AKIA" + "Q" * 16
    hex_token = "0123456789abcdef" * 2
    bad = [
        f"aws_access_key_id = {key_id}",
        "password: hunter2hunter2",
        "MLFLOW_TRACKING_PASSWORD=correct-horse",
        f"RAY_AUTH_TOKEN={hex_token}",
        "MLFLOW_TRACKING_URI=http://alice:pw1@mlflow.example:5000",
        "Authorization: Bearer " + "x" * 24,
        "-----BEGIN RSA " + "PRIVATE KEY-----",
    ]
    for text in bad:
        assert scan_text(text), f"not caught: {text!r}"
    good = [
        "secretName: conla-ray-auth",
        "RAY_AUTH_TOKEN_PATH=~/.ray/conla-k8s.token",
        'kubectl create secret generic x --from-literal=auth_token="$(openssl rand -hex 32)"',
        "export RAY_AUTH_MODE=token",
        "MLFLOW_TRACKING_PASSWORD=... or MLFLOW_TRACKING_TOKEN=...",
        "ImageId: ami-0123456789abcdef0",
        "MLFLOW_TRACKING_URI: http://mlflow.mlflow.svc:5000",
    ]
    for text in good:
        assert not scan_text(text), f"false alarm: {text!r}: {scan_text(text)}"
    assert scan_yaml({"kind": "Secret", "stringData": {"auth_token": "x"}})
    assert scan_yaml({"env": [{"name": "MLFLOW_TRACKING_PASSWORD", "value": "x"}]})
    assert scan_yaml({"token": "abc"})
    assert not scan_yaml({"env": [{"name": "MLFLOW_TRACKING_TOKEN", "valueFrom": {"secretKeyRef": {}}}]})
    assert not scan_yaml({"authOptions": {"mode": "token", "secretName": "conla-ray-auth"}})
    assert not scan_yaml({"file_mounts": {"/home/ubuntu/.ray/auth_token": "~/.ray/auth_token"}})


DASHBOARD_HOST = re.compile(r"dashboard-host['\"]?\s*[:=]\s*['\"]?([^'\"\s,}]+)")


@pytest.mark.parametrize("path", YAML_FILES, ids=rel)
def test_the_dashboard_listens_on_localhost_or_the_file_says_why(path):
    lines = path.read_text(encoding="utf-8").splitlines()
    for n, line in enumerate(lines):
        code = line.split("#", 1)[0] if not line.lstrip().startswith("#") else ""
        for m in DASHBOARD_HOST.finditer(code):
            if m.group(1) == "127.0.0.1":
                continue
            before = "\n".join(lines[max(0, n - 12) : n]).lower()
            assert "# dashboard-host exception" in before, (
                f"{rel(path)}:{n + 1}: dashboard-host {m.group(1)} without a '# dashboard-host exception:' "
                "comment above it saying why"
            )


# ----------------------------------------------------------------------------- runtime env


def test_runtime_env_has_the_env_vars_and_no_credentials():
    env = load_one(RUNTIME_ENV)
    env_vars = env["env_vars"]
    assert set(env_vars) >= REQUIRED_ENV, f"missing {REQUIRED_ENV - set(env_vars)}"
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in env_vars.items()), (
        "Ray wants every env var value as a string: quote them"
    )
    assert env_vars["HF_HUB_OFFLINE"] == "1" and env_vars["TRANSFORMERS_OFFLINE"] == "1"
    assert env_vars["DS_ACCELERATOR"] in ("cuda", "cpu")
    text = RUNTIME_ENV.read_text(encoding="utf-8")
    assert "MLFLOW_TRACKING_URI" in text, "say where MLFLOW_TRACKING_URI comes from"
    uri = env_vars.get("MLFLOW_TRACKING_URI", "")
    assert "@" not in uri, "MLFLOW_TRACKING_URI must not carry user:password@"


def test_runtime_env_is_valid_for_ray_and_excludes_the_venv():
    from ray._private.runtime_env.packaging import _get_excludes
    from ray.runtime_env import RuntimeEnv

    env = load_one(RUNTIME_ENV)
    RuntimeEnv(**{**env, "working_dir": "."})  # Ray's own validation, as `--working-dir .` gives it
    excluded = _get_excludes(REPO, env["excludes"])  # the matcher Ray uploads the working dir with
    for path in (".venv", ".venv/bin/python", "outputs", "outputs/stage1/ray", "mlflow.db", "mlruns"):
        assert excluded(REPO / path), f"{path} would be uploaded with the working dir"
    for path in ("conla/config.py", "jobs/stage1.py", "configs/stage1_ssv2.yaml", "cluster/runtime_env.yaml"):
        assert not excluded(REPO / path), f"{path} would be left out of the working dir"


# ----------------------------------------------------------------------------- the launcher


def test_launcher_has_what_ray_up_requires():
    config = load_one(LAUNCHER)
    assert isinstance(config.get("cluster_name"), str) and config["cluster_name"]
    assert isinstance(config.get("provider"), dict) and config["provider"].get("type")
    types = config.get("available_node_types")
    assert isinstance(types, dict) and types
    for name, node in types.items():
        assert isinstance(node.get("node_config"), dict) and node["node_config"], f"{name}: node_config"
        assert isinstance(node.get("resources"), dict), f"{name}: resources"
        for key in ("min_workers", "max_workers"):
            assert isinstance(node.get(key), int) and node[key] >= 0, f"{name}: {key}"
        assert node["min_workers"] <= node["max_workers"], f"{name}: min_workers > max_workers"
    assert config.get("head_node_type") in types, "head_node_type must name one of available_node_types"
    assert any(node["resources"].get("GPU", 0) >= 1 for node in types.values()), "no GPU node type"


def test_launcher_validates_against_rays_schema():
    util = pytest.importorskip("ray.autoscaler._private.util")
    prepared = util.prepare_config(load_one(LAUNCHER))  # fills the AWS defaults, as `ray up` does
    util.validate_config(prepared)  # raises on a schema violation
    assert prepared["head_node_type"] in prepared["available_node_types"]


def test_launcher_installs_the_package_with_the_nodes_torch():
    config = load_one(LAUNCHER)
    commands = [
        c
        for key in ("setup_commands", "head_setup_commands", "worker_setup_commands")
        for c in config.get(key) or []
    ]
    mounts = config.get("file_mounts") or {}
    synced = [remote for remote, local in mounts.items() if local in (".", "./")]
    assert synced, "file_mounts must sync the repository ('.') to the nodes"
    installs = [c for c in commands if re.search(r"pip install .*-e\s+(\S+)", c)]
    assert any(re.search(r"pip install .*-e\s+(\S+)", c).group(1).rstrip("/") in synced for c in installs), (
        f"no setup command installs the synced repository ({synced}) with `pip install -e`"
    )
    for command in commands:
        assert "whl/cpu" not in command and "torch==2.13.0" not in command, (
            f"the CPU torch pin must not reach the GPU nodes: {command}"
        )


def test_launcher_keeps_auth_on_and_the_dashboard_local():
    config = load_one(LAUNCHER)
    head = " ".join(config["head_start_ray_commands"])
    assert "RAY_AUTH_MODE=token ray start --head" in head
    assert "--dashboard-host=127.0.0.1" in head
    assert all(
        "ray start" not in c or "RAY_AUTH_MODE=token ray start" in c
        for c in config["worker_start_ray_commands"]
    )
    assert any(str(local).endswith(".ray/auth_token") for local in config["file_mounts"].values()), (
        "the token file must be copied to every node"
    )
    assert "RAY_AUTH_MODE=disabled" not in LAUNCHER.read_text(encoding="utf-8")


def test_launcher_rsync_excludes_the_venv_and_local_outputs():
    patterns = load_one(LAUNCHER)["rsync_exclude"]
    for path in (".venv", ".venv/lib/python3.11/site-packages/torch", "outputs/stage1", "mlflow.db"):
        assert rsync_excluded(path, patterns), f"{path} would be copied to the nodes"
    for path in ("conla/config.py", "jobs/stage1.py", "configs/stage2_7b.yaml"):
        assert not rsync_excluded(path, patterns), f"{path} would not be copied to the nodes"


def test_launcher_node_types_fit_the_paper_scale_stages():
    types = load_one(LAUNCHER)["available_node_types"]
    for command in doc_job_commands():
        name, cfg = job_config(command)
        if name not in ("stage1", "stage2", "stage3") or not cfg.scaling.use_gpu:
            continue
        per = cfg.scaling.cpus_per_worker
        fit = sum(
            node["max_workers"]
            * min(int(node["resources"].get("GPU", 0)), int(node["resources"].get("CPU", 0) // per))
            for node in types.values()
        )
        assert fit >= cfg.scaling.num_workers, (
            f"`{command}` needs {cfg.scaling.num_workers} GPU workers, the node types hold {fit}"
        )
        if name in ("stage2", "stage3"):
            # The driver asks for conla_driver (docs): a node type with it must also hold every worker.
            assert "conla_driver" in command, f"`{command}`: submit with --entrypoint-resources conla_driver"
            hosts = [n for n in types.values() if n["resources"].get("conla_driver")]
            assert hosts, "no node type offers conla_driver"
            assert all(
                n["resources"].get("GPU", 0) >= cfg.scaling.num_workers
                and n["resources"].get("CPU", 0) >= cfg.scaling.num_workers * per
                for n in hosts
            ), "the conla_driver node type must hold all the Train workers"


# ----------------------------------------------------------------------------- KubeRay


@pytest.mark.parametrize("path", KUBERAY_FILES, ids=rel)
def test_kuberay_manifests_are_ray_io_v1_with_names(path):
    for doc in load_docs(path):
        assert doc.get("apiVersion") == "ray.io/v1", f"{rel(path)}: apiVersion"
        assert doc.get("kind") in ("RayCluster", "RayJob", "RayService"), (
            f"{rel(path)}: kind {doc.get('kind')}"
        )
        name = (doc.get("metadata") or {}).get("name")
        assert isinstance(name, str) and DNS_1123.match(name) and len(name) <= 50, (
            f"{rel(path)}: metadata.name"
        )
        expected = {"rayjob": "RayJob", "rayservice": "RayService"}.get(
            path.name.split("-")[0].split(".")[0], "RayCluster"
        )
        assert doc["kind"] == expected, f"{rel(path)} holds a {doc['kind']}"


def check_cluster_spec(where: str, spec: dict, tracked: bool = True) -> None:
    """``tracked``: the cluster runs jobs that log to MLflow (every one but the RayService's)."""
    assert str(spec.get("rayVersion", "")).startswith("2."), f"{where}: rayVersion"
    assert (spec.get("authOptions") or {}).get("mode") == "token", f"{where}: authOptions.mode must be token"
    head = spec["headGroupSpec"]
    params = head["rayStartParams"]
    assert isinstance(params, dict) and "dashboard-host" in params, f"{where}: head rayStartParams"
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in params.items()), (
        f"{where}: rayStartParams values must be strings"
    )
    pods = [("head", head["template"])]
    groups = spec["workerGroupSpecs"]
    assert groups, f"{where}: no workerGroupSpecs"
    names = [g["groupName"] for g in groups]
    assert len(set(names)) == len(names), f"{where}: duplicate groupName"
    for group in groups:
        g = f"{where}: group {group.get('groupName')}"
        for key in ("replicas", "minReplicas", "maxReplicas"):
            assert isinstance(group.get(key), int) and group[key] >= 0, f"{g}: {key}"
        assert group["minReplicas"] <= group["replicas"] <= group["maxReplicas"], (
            f"{g}: replicas out of range"
        )
        assert isinstance(group.get("rayStartParams"), dict), f"{g}: rayStartParams"
        assert all(isinstance(v, str) for v in group["rayStartParams"].values()), (
            f"{g}: rayStartParams values"
        )
        pods.append((group["groupName"], group["template"]))
    gpu_groups = 0
    for name, template in pods:
        containers = ray_containers(template)
        assert containers, f"{where}: {name} has no containers"
        for c in containers:
            assert c.get("image"), f"{where}: {name}: image"
            limits = (c.get("resources") or {}).get("limits") or {}
            assert "cpu" in limits and "memory" in limits, f"{where}: {name}: resources.limits cpu and memory"
            requests = (c.get("resources") or {}).get("requests") or {}
            if "nvidia.com/gpu" in limits:
                assert int(limits["nvidia.com/gpu"]) >= 1
                assert str(requests.get("nvidia.com/gpu", limits["nvidia.com/gpu"])) == str(
                    limits["nvidia.com/gpu"]
                ), f"{where}: {name}: GPU requests must equal limits"
                gpu_groups += name != "head"
            env = {e["name"]: e for e in c.get("env") or []}
            uri = env.get("MLFLOW_TRACKING_URI")
            assert not tracked or (uri and "valueFrom" in uri and "value" not in uri), (
                f"{where}: {name}: MLFLOW_TRACKING_URI must come from a ConfigMap/Secret (valueFrom)"
            )
            mounts = {m["mountPath"] for m in c.get("volumeMounts") or []}
            assert "/data" in mounts, f"{where}: {name}: the shared storage is not mounted at /data"
    assert gpu_groups, f"{where}: no worker group with nvidia.com/gpu limits"


@pytest.mark.parametrize("path", KUBERAY_FILES, ids=rel)
def test_kuberay_cluster_specs(path):
    for doc in load_docs(path):
        spec = cluster_spec(doc)
        if spec is None:
            assert doc["spec"].get("clusterSelector"), (
                f"{rel(path)}: neither rayClusterSpec nor clusterSelector"
            )
            continue
        check_cluster_spec(
            f"{rel(path)} {doc['metadata']['name']}", spec, tracked=doc["kind"] != "RayService"
        )


def test_the_rayservice_serves_the_builder_with_a_key_from_a_secret(monkeypatch):
    """serveConfigV2 is a valid Serve config whose app is conla.serve:app with args the builder reads;
    its proxies listen beyond loopback, so every Ray container gets CONLA_SERVE_API_KEY from a Secret,
    and without it the builder's config is refused."""
    from ray.serve.schema import ServeDeploySchema

    from conla.config import ConfigError
    from conla.serve.application import config_from_args
    from conla.serve.config import API_KEY_ENV

    doc = load_one(KUBERAY / "rayservice.yaml")
    serve_config = ServeDeploySchema.model_validate(yaml.safe_load(doc["spec"]["serveConfigV2"]))
    (app,) = serve_config.applications
    assert app.import_path == "conla.serve:app" and app.route_prefix == "/act"
    assert serve_config.http_options.host == "0.0.0.0" and app.args["http"]["host"] == "0.0.0.0"
    monkeypatch.delenv(API_KEY_ENV, raising=False)
    with pytest.raises(ConfigError, match=API_KEY_ENV):
        config_from_args(app.args)
    monkeypatch.setenv(API_KEY_ENV, "from-the-secret")
    cfg = config_from_args(app.args)
    assert cfg.init.from_.startswith("/data/")  # the PVC every pod mounts
    assert cfg.replicas.use_gpu and cfg.replicas.autoscaling is not None and cfg.batching.max_batch_size > 1
    spec = cluster_spec(doc)
    pods = [spec["headGroupSpec"]["template"]] + [g["template"] for g in spec["workerGroupSpecs"]]
    gpu_groups = [g for g in spec["workerGroupSpecs"] if "nvidia.com/gpu" in str(g)]
    assert sum(g["maxReplicas"] for g in gpu_groups) >= cfg.replicas.autoscaling.max_replicas
    for pod in pods:
        for c in ray_containers(pod):
            env = {e["name"]: e for e in c.get("env") or []}
            key = env.get(API_KEY_ENV)
            assert key and "value" not in key and key["valueFrom"]["secretKeyRef"]["name"], c["name"]
            assert 8000 in {p["containerPort"] for p in c.get("ports") or []}, f"{c['name']}: no serve port"


def test_the_long_running_raycluster_keeps_its_dashboard_local():
    for doc in load_docs(KUBERAY / "raycluster.yaml"):
        assert doc["spec"]["headGroupSpec"]["rayStartParams"]["dashboard-host"] == "127.0.0.1"


@pytest.mark.parametrize("path", [p for p in KUBERAY_FILES if p.name.startswith("rayjob")], ids=rel)
def test_rayjob_entrypoint_runtime_env_and_resources(path):
    runtime_env = load_one(RUNTIME_ENV)["env_vars"]
    for doc in load_docs(path):
        spec = doc["spec"]
        where = f"{rel(path)} {doc['metadata']['name']}"
        name, cfg = job_config(spec["entrypoint"])
        assert name in ("stage1", "stage2", "stage3", "prepare", "label-latents"), where

        env = yaml.safe_load(spec["runtimeEnvYAML"])
        assert isinstance(env, dict) and isinstance(env.get("env_vars"), dict), f"{where}: runtimeEnvYAML"
        assert set(env["env_vars"]) >= REQUIRED_ENV, (
            f"{where}: runtimeEnvYAML lacks {REQUIRED_ENV - set(env['env_vars'])}"
        )
        assert env["env_vars"] == runtime_env, (
            f"{where}: runtimeEnvYAML env_vars differ from cluster/runtime_env.yaml"
        )
        from ray.runtime_env import RuntimeEnv

        RuntimeEnv(**env)
        assert spec.get("submissionMode", "K8sJobMode") in SUBMISSION_MODES, f"{where}: submissionMode"
        assert isinstance(spec.get("shutdownAfterJobFinishes"), bool), f"{where}: shutdownAfterJobFinishes"

        cluster = spec.get("rayClusterSpec")
        if cluster is None:
            continue
        head_cpus = cpu_quantity(cluster["headGroupSpec"]["rayStartParams"].get("num-cpus", "1"))
        entry_cpus = float(spec.get("entrypointNumCpus", 0))
        if head_cpus == 0:
            assert entry_cpus > 0 or spec.get("entrypointResources"), (
                f"{where}: the head has no CPU; give the driver entrypointNumCpus so that it runs on a worker"
            )
        # The paths the job reads and writes lie on the shared storage every pod mounts.
        mounts = {
            m["mountPath"]
            for group in cluster["workerGroupSpecs"]
            for c in ray_containers(group["template"])
            for m in c.get("volumeMounts") or []
        }
        for item in parse_job_command(spec["entrypoint"])[2]:
            key, value = item.split("=", 1)
            if PATH_KEYS.match(key) and value.startswith("/"):
                assert any(value == m or value.startswith(m.rstrip("/") + "/") for m in mounts), (
                    f"{where}: {key}={value} is not on a mounted volume ({sorted(mounts)})"
                )
        if not cfg.scaling.use_gpu:
            continue
        gpus = cpus = fit = 0.0
        for group in cluster["workerGroupSpecs"]:
            limits = ray_containers(group["template"])[0]["resources"]["limits"]
            pod_gpus = int(limits.get("nvidia.com/gpu", 0))
            pod_cpus = cpu_quantity(limits["cpu"])
            gpus += group["replicas"] * pod_gpus
            cpus += group["replicas"] * pod_cpus
            fit += group["replicas"] * min(pod_gpus, int(pod_cpus // cfg.scaling.cpus_per_worker))
        need = cfg.scaling.num_workers
        assert fit >= need, f"{where}: the config wants {need} GPU workers, the cluster holds {fit:g}"
        assert cpus >= need * cfg.scaling.cpus_per_worker + entry_cpus, f"{where}: not enough worker CPUs"


# ----------------------------------------------------------------------------- the doc and the image


def test_doc_job_commands_name_existing_jobs_and_configs_that_load():
    commands = doc_job_commands()
    assert commands, "docs/cluster.md has no `python jobs/... -c ...` command"
    seen = set()
    for command in commands:
        name, _ = job_config(command)
        seen.add(name)
        assert "--runtime-env cluster/runtime_env.yaml" in command, f"`{command}`: pass the runtime env"
    assert {"prepare", "stage1", "label-latents", "stage2", "stage3"} <= seen, f"stages in the doc: {seen}"


def test_doc_covers_start_submit_follow_resume_and_teardown():
    text = DOC.read_text(encoding="utf-8")
    for needle in (
        "ray up cluster/ray-cluster.yaml",
        "ray attach cluster/ray-cluster.yaml",
        "ray dashboard cluster/ray-cluster.yaml",
        "kubectl apply -f cluster/kuberay/raycluster.yaml",
        "kubectl apply -f cluster/kuberay/rayjob-stage1.yaml",
        "ray job logs -f",
        "ray job stop",
        "ray down cluster/ray-cluster.yaml",
        "MLFLOW_TRACKING_URI",
        "stage1-stage1_ssv2",
        "checkpoint.max_failures",
        "RAY_AUTH_MODE=token",
    ):
        assert needle in text, f"docs/cluster.md does not mention {needle!r}"
    assert "RAY_AUTH_MODE=disabled`" not in text.replace("Never set `RAY_AUTH_MODE=disabled`", "")


def test_dockerfile_brings_a_cuda_torch_and_never_the_venv():
    text = (CLUSTER / "Dockerfile").read_text(encoding="utf-8")
    copies = re.findall(r"^COPY\s+(?:--\S+\s+)*(.+)$", text, flags=re.M)
    assert copies and not any(re.search(r"(^|\s)\.(\s|$)|\.venv", c) for c in copies), (
        "copy named folders only: `COPY . ` would take .venv and outputs along"
    )
    assert "pip install" in text and "-e ." in text
    assert re.search(r"download\.pytorch\.org/whl/cu\d+", text), "torch from a CUDA wheel index"
    assert "whl/cpu" not in text
    # the image's layout is what the RayJob entrypoints run
    workdir = re.search(r"^WORKDIR\s+(\S+)", text, flags=re.M).group(1)
    for _, doc in rayjobs():
        assert doc["spec"]["entrypoint"].split()[1].startswith(workdir + "/jobs/"), doc["metadata"]["name"]


def test_json_custom_resources_parse():
    """Custom resources in KubeRay's quoted rayStartParams form are valid JSON once unquoted."""
    for _, doc in kuberay_docs():
        spec = cluster_spec(doc)
        for group in (spec or {}).get("workerGroupSpecs", []):
            value = group["rayStartParams"].get("resources")
            if value is not None:
                assert isinstance(json.loads(value[1:-1].replace("\\", "")), dict), value


def test_the_cluster_runs_the_ray_version_that_installs_are_pinned_to():
    """A client and a cluster of different Ray versions do not talk: the image, every KubeRay
    rayVersion and the docs name the Ray of constraints.txt."""
    (locked,) = re.findall(r"^ray==([\w.]+)$", (REPO / "constraints.txt").read_text(), flags=re.M)
    named = set()
    for path in [*SCANNED_FILES, CLUSTER / "Dockerfile"]:
        text = path.read_text(encoding="utf-8")
        named |= {(rel(path), v) for v in re.findall(r"rayproject/ray:(\d+\.\d+\.\d+)", text)}
        named |= {(rel(path), v) for v in re.findall(r'rayVersion:\s*"?(\d+\.\d+\.\d+)', text)}
    assert named, "no Ray version found in the cluster files"
    wrong = sorted(f"{where}: {v}" for where, v in named if v != locked)
    assert not wrong, f"constraints.txt pins ray=={locked}; these name another: {wrong}"
