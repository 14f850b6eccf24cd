"""The one skeleton every job runs in: a :class:`Job` says what the job is, :func:`run_job` runs it.

A job is a typed config class, a pre-flight ``check(cfg)`` that is pure and runs before Ray starts
(bad config values and missing inputs fail here, before any work), and a ``body(ctx)`` that does the
work. :func:`run_job` owns everything in between, the same way for every job:

1. ``check(cfg)``; what it returns is ``ctx.info``;
2. the output folder (``output.dir``): the job's earlier outputs there are replaced, or with
   ``output.overwrite=false`` the job refuses to start (training checkpoints are not outputs: a
   rerun resumes from them);
3. the resolved config saved as ``<output.dir>/config.yaml``;
4. the MLflow run, found again by its stable name (a child of ``parent`` in a pipeline or sweep),
   with the config as params, marked FAILED when the body raises;
   (before 1: every path key that names an object store, ``s3://`` and the like, is checked for a
   known scheme and credentials (:func:`check_locations`); an ``init.from`` that is an MLflow model
   URI is downloaded and replaced by the local export folder, the URI kept as the run's tag
   ``conla.init_uri``, and one in an object store is copied to the local cache the same way; so is a
   ``model.pretrained`` folder in an object store, its URI kept as the tag ``conla.pretrained_uri``)

An ``output.dir`` in an object store: the job writes its small files into a local staging folder
(``ctx.out``) and the tables it writes with Ray Data straight to the store (``ctx.dest``); when
the body returns, the staging folder is uploaded beside them.
5. Ray, started (or joined) with this job's ``ray`` section;
6. ``body(ctx)``, whose result the CLI prints with ``describe(result)``; ``seconds_total`` logged.

The table of jobs (name -> :class:`Job`) is :mod:`conla.registry`; the CLI, ``jobs/*.py``, the
pipeline and the tests all go through it.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from conla import storage
from conla.config import ConfigError, Section, save_config
from conla.ray_utils import ensure_ray
from conla.tracking import Run, start_run


@dataclasses.dataclass(frozen=True)
class Job:
    name: str  # the CLI subcommand and the MLflow tag conla.job
    config: type[Section]
    body: Callable[[JobContext], Any]
    help: str
    check: Callable[[Any], Any] | None = None
    # Names under output.dir that this job writes and a rerun replaces (output.overwrite=false:
    # refuses); what they are, for the refusal.
    outputs: tuple[str, ...] = ()
    holds: str = "outputs of this job"
    uses_output: bool = True  # False: no output folder, no saved config (serve, plan-memory)
    tracked: bool = True  # an MLflow run
    ray: bool = True  # start or join Ray before the body
    needs_config: bool = True  # -c is required on the command line
    # False: a model.pretrained folder in an object store is not copied here (plan-memory reads only
    # a local folder's config.json, and notes one that is elsewhere).
    fetches_pretrained: bool = True
    # The MLflow run's name when tracking.run_name is not set; default "<job>-<output folder's name>".
    run_name: Callable[[Any, Path], str] | None = None
    describe: Callable[[Any], str] = lambda result: result.describe()
    # Replaces the `outputs` rule for a job whose earlier outputs need more than removing files (the
    # sweep: Tune's experiment and its MLflow runs): (cfg, info, out) before the config is saved.
    output_policy: Callable[[Any, Any, Path], None] | None = None
    # Loads the config from a YAML path and overrides (default: conla.config.load_config of `config`).
    load: Callable[[Any, list[str]], Any] | None = None

    def load_config(self, path: str | None, overrides: list[str]) -> Any:
        from conla.config import load_config

        return self.load(path, overrides) if self.load else load_config(self.config, path, overrides)


@dataclasses.dataclass
class JobContext:
    """What a job's body gets: its config, the check's result, the folder, the MLflow run."""

    job: Job
    cfg: Any
    info: Any
    out: Path | None
    run: Run
    options: dict[str, Any]  # keyword arguments of run_job beyond the config (e.g. Tune callbacks)
    started: float
    # The inputs copied from an object store before the body: local copy -> URI. Training workers
    # on other nodes make the same copy from the URI (``storage.node_copy``).
    fetched: dict[str, str] = dataclasses.field(default_factory=dict)

    @property
    def dest(self) -> str:
        """Where the outputs end up: ``output.dir`` as given when it is an object-store URI (``out``
        is then the local staging folder), else the local folder ``out``."""
        given = self.cfg.output.dir
        return given.rstrip("/") if storage.is_remote(given) else str(self.out)

    @property
    def run_name(self) -> str:
        """The MLflow run's name, also the Ray Train run's (so a rerun finds both again)."""
        tracking = getattr(self.cfg, "tracking", None)
        if tracking is not None and tracking.run_name:
            return tracking.run_name
        # The output folder's own name (not the staging folder's, for an object-store output.dir).
        named = (
            self.out
            if self.out is None or not storage.is_remote(self.cfg.output.dir)
            else Path(storage.name(self.dest))
        )
        if self.job.run_name:
            return self.job.run_name(self.cfg, named)
        return f"{self.job.name}-{named.name}"


# Config keys that name data, as (section, field): each may be a local path or an object-store URI.
LOCATION_KEYS = (
    ("dataset", "root"),
    ("dataset", "labels"),
    ("dataset", "annotations"),
    ("dataset", "manifest"),
    ("data", "dir"),
    ("init", "from_"),
    ("output", "dir"),
    ("tracking", "artifact_location"),
)


def check_locations(cfg: Any) -> None:
    """Every object-store URI among the config's data keys has a known scheme and credentials in
    the environment; a ConfigError naming the key otherwise (local paths are checked later)."""
    for section, field in LOCATION_KEYS:
        value = getattr(getattr(cfg, section, None), field, None)
        if isinstance(value, str):
            storage.check(value, f"{section}.{field.rstrip('_')}")


def staging_dir(uri: str) -> Path:
    """The local folder a job writes into for the object-store ``output.dir`` ``uri``."""
    import hashlib

    key = hashlib.sha256(uri.rstrip("/").encode()).hexdigest()[:16]
    return storage.cache_dir() / "staging" / f"{storage.name(uri)}-{key}"


def prepare_remote_output(job: Job, cfg: Any) -> Path:
    """:func:`prepare_output` for an object-store ``output.dir``: the earlier outputs are removed
    from the store, and a fresh local staging folder is returned."""
    uri = cfg.output.dir.rstrip("/")
    earlier = [storage.join(uri, name) for name in job.outputs if storage.exists(storage.join(uri, name))]
    if earlier and not cfg.output.overwrite:
        raise ConfigError(
            f"output.dir: {uri} already holds {job.holds}; pass output.overwrite=true or choose another folder"
        )
    for path in earlier:
        storage.delete(path)
    out = staging_dir(uri)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    return out


def prepare_output(job: Job, cfg: Any) -> Path:
    """The resolved output folder, with this job's earlier outputs removed; or a ConfigError when
    ``output.overwrite`` is false and there are some."""
    if storage.is_remote(cfg.output.dir):
        return prepare_remote_output(job, cfg)
    out = Path(cfg.output.dir).resolve()
    earlier = [out / name for name in job.outputs if (out / name).exists()]
    if earlier and not cfg.output.overwrite:
        raise ConfigError(
            f"output.dir: {out} already holds {job.holds}; pass output.overwrite=true or choose another folder"
        )
    for path in earlier:
        shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def run_job(job: Job, cfg: Any, parent: Run | None = None, **options: Any) -> Any:
    """Run ``job`` with the resolved config ``cfg`` through the skeleton (see the module docstring)."""
    if not isinstance(cfg, job.config):
        raise TypeError(f"job {job.name} takes a {job.config.__name__}, got {type(cfg).__name__}")
    started = time.perf_counter()
    check_locations(cfg)
    init_uri = fetch_init(cfg)
    pretrained_uri = fetch_pretrained(cfg) if job.fetches_pretrained else None
    info = job.check(cfg) if job.check else None
    out = None
    if job.uses_output:
        out = prepare_output(job, cfg)
        if job.output_policy:
            job.output_policy(cfg, info, out)
        save_config(cfg, out / "config.yaml")
    ctx = JobContext(job, cfg, info, out, Run(None, None, None), options, started)
    if init_uri and storage.is_remote(init_uri):
        ctx.fetched[cfg.init.from_] = init_uri
    if pretrained_uri:
        ctx.fetched[cfg.model.pretrained] = pretrained_uri
    if not job.tracked:
        return _finish(ctx, _body(ctx))
    with start_run(cfg.tracking, job.name, cfg, ctx.run_name, parent=parent) as run:
        ctx.run = run
        if init_uri:
            run.set_tags({"conla.init_uri": init_uri})
        if pretrained_uri:
            run.set_tags({"conla.pretrained_uri": pretrained_uri})
        result = _finish(ctx, _body(ctx))
        run.log_metrics({"seconds_total": time.perf_counter() - started})
    return result


def _finish(ctx: JobContext, result: Any) -> Any:
    """Upload the staging folder of an object-store ``output.dir`` (the job's small files)."""
    if ctx.out is not None and storage.is_remote(ctx.cfg.output.dir):
        storage.upload_dir(ctx.out, ctx.dest)
    return result


def fetch_init(cfg: Any) -> str | None:
    """When ``init.from`` is an MLflow model URI (``models:/NAME/VERSION``, ``runs:/RUN_ID/PATH``),
    download it and point ``init.from`` at the local export folder; the URI, or None."""
    from conla.tracking import fetch_model, is_model_uri

    init = getattr(cfg, "init", None)
    if init is not None and storage.is_remote(init.from_):
        uri = init.from_
        init.from_ = str(storage.local_copy(uri, "init"))
        return uri
    if init is None or not is_model_uri(init.from_):
        return None
    uri = init.from_
    init.from_ = str(fetch_model(uri, getattr(cfg, "tracking", None)))
    return uri


def fetch_pretrained(cfg: Any) -> str | None:
    """When ``model.pretrained`` (stages 2 and 3: a Hugging Face LLaVA folder) is in an object store,
    copy it to the local cache and point the key at the copy; the URI, or None."""
    model = getattr(cfg, "model", None)
    uri = getattr(model, "pretrained", None)
    if not isinstance(uri, str) or not storage.is_remote(uri):
        return None
    storage.check(uri, "model.pretrained")
    if not storage.is_file(storage.join(uri, "config.json")):
        raise ConfigError(
            f"model.pretrained: {uri!r} has no config.json; give a Hugging Face LLaVA checkpoint folder"
        )
    model.pretrained = str(storage.local_copy(uri, "pretrained"))
    return uri


def _body(ctx: JobContext) -> Any:
    if ctx.job.ray:
        ensure_ray(ctx.cfg.ray)
    return ctx.job.body(ctx)
