"""MLflow, from one process (the driver or rank 0): run identity, flattened params, artifacts.

The tracking store is ``MLFLOW_TRACKING_URI`` when set, else the config's ``tracking.uri``, else a
SQLite file ``mlflow.db`` in the working directory. A run is found again by its name within the
experiment, so re-running a job continues its run instead of creating a duplicate.

``fetch_model`` brings a logged model (``models:/NAME/VERSION``, ``runs:/RUN_ID/PATH``) to a local
folder, for ``init.from``; logging one is :mod:`conla.models.mlflow_models`.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from conla.config import (
    ConfigError,
    Section,
    TrackingConfig,
    dump_yaml,
    flatten,
    is_secret_key,
    redact,
    to_dict,
)

MAX_PARAM_LENGTH = 6000  # MLflow 3 limit for a param value
MODEL_URI_PREFIXES = ("models:/", "runs:/")
EXPORT_ARTIFACT = "export"  # the key of the export folder among a logged conla model's artifacts
CACHE_ENV = "CONLA_CACHE"  # where fetched models are kept (default ~/.cache/conla)


def resolve_uri(cfg: TrackingConfig) -> str:
    uri = os.environ.get("MLFLOW_TRACKING_URI") or cfg.uri
    if not uri:
        return f"sqlite:///{Path('mlflow.db').resolve()}"
    if "://" not in uri:  # a bare path means a SQLite file
        return f"sqlite:///{Path(uri).resolve()}"
    return uri


@contextlib.contextmanager
def store_lock(uri: str) -> Iterator[None]:
    """One process at a time in this block for a SQLite store (no-op for a tracking server): two jobs
    started together on a new ``mlflow.db`` would both create its tables, and MLflow's migration
    fails for the second ("Online migration expected to match one row"), or both create the
    experiment. The lock is ``<db>.lock`` beside the file."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    db = Path(uri.removeprefix("sqlite:///"))
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{db}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def artifact_location(cfg: TrackingConfig) -> str | None:
    """``tracking.artifact_location`` as MLflow takes it: an object-store URI as given (MLflow's S3
    client, boto3, reads AWS_ENDPOINT_URL or MLFLOW_S3_ENDPOINT_URL and the AWS credentials), a
    local folder as an absolute ``file://`` URI."""
    where = cfg.artifact_location
    if not where:
        return None
    if "://" in where:
        return where.rstrip("/")
    return Path(where).resolve().as_uri()


def config_params(cfg: Section) -> dict[str, str]:
    """Flattened config as MLflow params; values that look like credentials are never logged."""
    params = {}
    for key, value in flatten(to_dict(cfg)).items():
        if is_secret_key(key):
            continue
        params[key] = redact(str(value))[:MAX_PARAM_LENGTH]
    return params


class Run:
    """A thin handle on an active MLflow run (or a no-op when tracking is disabled)."""

    def __init__(
        self,
        client: Any | None,
        run_id: str | None,
        uri: str | None,
        experiment: str | None = None,
        name: str | None = None,
    ):
        self.client, self.run_id, self.uri = client, run_id, uri
        self.experiment, self.name = experiment, name  # for describe()

    @property
    def enabled(self) -> bool:
        return self.client is not None

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        if self.enabled:
            for key, value in metrics.items():
                self.client.log_metric(self.run_id, key, float(value), step=step or 0)

    def log_params(self, params: Mapping[str, Any]) -> None:
        if self.enabled:
            from mlflow.entities import Param

            batch = [Param(k, redact(str(v))[:MAX_PARAM_LENGTH]) for k, v in params.items()]
            existing = self.client.get_run(self.run_id).data.params
            batch = [p for p in batch if p.key not in existing]  # params are immutable in MLflow
            for i in range(0, len(batch), 100):
                self.client.log_batch(self.run_id, params=batch[i : i + 100])

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        if self.enabled:
            self.client.log_artifact(self.run_id, str(path), artifact_path)

    def log_dict(self, data: Any, name: str) -> None:
        """``data`` as the artifact ``name``: YAML for a .yaml/.yml name, JSON (indented) otherwise."""
        if self.enabled:
            self.client.log_dict(self.run_id, data, name)

    def log_figure(self, figure: Any, name: str) -> None:
        if self.enabled:
            self.client.log_figure(self.run_id, figure, name)

    def set_tags(self, tags: Mapping[str, str]) -> None:
        if self.enabled:
            for key, value in tags.items():
                self.client.set_tag(self.run_id, key, redact(str(value)))

    def describe(self) -> str:
        if not self.enabled:
            return "MLflow tracking disabled (tracking.enabled=false)"
        uri = redact(self.uri or "")  # the password stays in the environment (MLFLOW_TRACKING_PASSWORD)
        where = ", ".join(
            part
            for part in (
                f"experiment {self.experiment}" if self.experiment else "",
                f"run name {self.name}" if self.name else "",
            )
            if part
        )
        where = f"{where}; " if where else ""
        return f"MLflow run {self.run_id} in {uri} ({where}open with: mlflow ui --backend-store-uri {uri})"


@contextlib.contextmanager
def start_run(
    cfg: TrackingConfig, job: str, resolved: Section, default_name: str, parent: Run | None = None
) -> Iterator[Run]:
    """Find or create the run named ``cfg.run_name or default_name``; log the resolved config as
    params and as ``config.yaml``; mark it FINISHED or FAILED on exit."""
    if not cfg.enabled:
        yield Run(None, None, None)
        return
    from mlflow.tracking import MlflowClient

    uri = resolve_uri(cfg)
    with store_lock(uri):  # the first client of a new store creates its tables
        client = MlflowClient(tracking_uri=uri)
        experiment = client.get_experiment_by_name(cfg.experiment)
        if experiment:
            experiment_id = experiment.experiment_id
        else:
            experiment_id = client.create_experiment(cfg.experiment, artifact_location=artifact_location(cfg))
    name = cfg.run_name or default_name
    found = client.search_runs(
        [experiment_id], filter_string=f"tags.mlflow.runName = '{name}'", max_results=1
    )
    tags = {"mlflow.runName": name, "conla.job": job}
    if parent is not None and parent.enabled:
        tags["mlflow.parentRunId"] = parent.run_id
    if found:
        run_id = found[0].info.run_id
        client.update_run(run_id, status="RUNNING")
    else:
        run_id = client.create_run(experiment_id, tags=tags, run_name=name).info.run_id
    run = Run(client, run_id, uri, experiment=cfg.experiment, name=name)
    run.log_params(config_params(resolved))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        path.write_text(dump_yaml(resolved))
        run.log_artifact(path)
    try:
        yield run
    except BaseException:
        client.set_terminated(run_id, status="FAILED")
        raise
    client.set_terminated(run_id, status="FINISHED")


# ----------------------------------------------------------------------------- logged models


def is_model_uri(value: Any) -> bool:
    return isinstance(value, str) and value.startswith(MODEL_URI_PREFIXES)


def fetch_model(uri: str, tracking: TrackingConfig | None = None, key: str = "init.from") -> Path:
    """The local folder of the logged model or artifact at ``uri`` (``models:/NAME/VERSION``,
    ``models:/NAME@ALIAS``, ``runs:/RUN_ID/PATH``): for a model conla logged, its ``export`` artifact
    (the stage's ``export/`` folder), else the artifact itself. Downloaded from the tracking store
    (``MLFLOW_TRACKING_URI``, else ``tracking.uri``, else ``mlflow.db`` here) into the cache
    (``$CONLA_CACHE``, default ``~/.cache/conla``): a URI that names a fixed version or a run's
    artifact once, an alias or ``latest`` again every time. A URI that names nothing is a
    ConfigError naming ``key``; what the folder holds is for the job's own checks."""
    import mlflow
    from mlflow.exceptions import MlflowException

    tracking_uri = resolve_uri(tracking or TrackingConfig())
    digest = hashlib.sha256(f"{tracking_uri}\n{uri}".encode()).hexdigest()[:16]
    target = Path(os.environ.get(CACHE_ENV) or "~/.cache/conla").expanduser() / "models" / digest
    done = target / ".fetched.json"
    if not (done.is_file() and _immutable(uri)):
        shutil.rmtree(target, ignore_errors=True)
        target.mkdir(parents=True)
        try:
            with use_store(tracking_uri):  # models:/ URIs are looked up in the process-wide registry
                local = mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(target))
        except (MlflowException, OSError) as err:
            shutil.rmtree(target, ignore_errors=True)
            reason = getattr(err, "message", None) or str(err)
            raise ConfigError(
                f"{key}: cannot fetch {uri} from the MLflow store {redact(tracking_uri)}: {reason}"
            ) from None
        # A run's artifact lands in a subfolder named after it, a registered model's files in target.
        done.write_text(json.dumps({"uri": uri, "path": str(local)}))
    root = Path(json.loads(done.read_text())["path"])
    return _logged_export(root, uri, key) if (root / "MLmodel").is_file() else root


@contextlib.contextmanager
def use_store(uri: str) -> Iterator[None]:
    """MLflow's fluent API (logging a model, registering it, resolving ``models:/``) reads the
    process-wide tracking and registry URI, which MLflow keeps in ``MLFLOW_TRACKING_URI``: set it
    to ``uri`` for the block, then put back exactly what was there."""
    import mlflow

    previous = os.environ.get("MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(uri)
    try:
        yield
    finally:
        mlflow.set_tracking_uri(previous)


def _immutable(uri: str) -> bool:
    """Whether ``uri`` always names the same files (a run's artifact, a numbered version, a logged model)."""
    return uri.startswith("runs:/") or bool(re.fullmatch(r"models:/(m-[0-9a-f]+|[^/@]+/\d+)/?", uri))


def _logged_export(root: Path, uri: str, key: str) -> Path:
    """The ``export`` artifact of the downloaded MLflow model ``root`` (its ``MLmodel`` says where)."""
    import yaml

    try:
        flavors = yaml.safe_load((root / "MLmodel").read_text()).get("flavors", {})
        return root / flavors["python_function"]["artifacts"][EXPORT_ARTIFACT]["path"]
    except (yaml.YAMLError, AttributeError, KeyError, TypeError):
        raise ConfigError(
            f"{key}: {uri} is an MLflow model that conla did not log (no {EXPORT_ARTIFACT!r} artifact); "
            "give a conla-lam or conla-policy model, or an export folder"
        ) from None
