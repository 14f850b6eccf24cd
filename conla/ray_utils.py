"""Connecting to Ray the same way in every job: an existing cluster (``ray job submit`` sets
RAY_ADDRESS; or ``ray.address`` in the config) or a local one started on demand."""

from __future__ import annotations

import json
import logging
import os

from conla import logs, storage
from conla.config import RayConfig

# Env vars the workers need, passed through runtime_env (only some reach Train workers by themselves).
PASSTHROUGH_ENV = ("MLFLOW_TRACKING_URI", "DS_ACCELERATOR", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")


def ensure_ray(cfg: RayConfig) -> bool:
    """Initialise Ray unless it already is, and set this driver's Ray Data options. Returns True when
    this call started Ray."""
    import ray

    if ray.is_initialized():
        configure_data_context()
        return False
    # Under `ray job submit` the job's runtime env already reaches every worker, and Ray refuses a
    # ray.init runtime env that sets one of its env vars again ("Failed to merge the Job's runtime env").
    job_config = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR") or "{}")
    job_runtime_env = job_config.get("runtime_env") or {}
    address = cfg.address or os.environ.get("RAY_ADDRESS")
    kwargs = {"runtime_env": ray_runtime_env(job_runtime_env)}
    if address:
        ray.init(address=address, logging_level=logging.WARNING, **kwargs)
    else:
        # address="local": always a new cluster of this process's own (a bare ray.init() would attach to
        # whatever `ray start` cluster this machine ran last, and refuse num_cpus).
        ray.init(
            address="local",
            num_cpus=cfg.num_cpus,
            include_dashboard=False,
            logging_level=logging.WARNING,
            **kwargs,
        )
    configure_data_context()
    return True


def ray_runtime_env(job_runtime_env: dict | None = None) -> dict:
    """The runtime env of ``ray.init``: the pass-through env vars and the log filters of
    :mod:`conla.logs` in every worker (none with ``--verbose``), less what the job's own runtime env
    (``ray job submit``) already sets."""
    job_runtime_env = job_runtime_env or {}
    job_env = job_runtime_env.get("env_vars") or {}
    env = {k: os.environ[k] for k in PASSTHROUGH_ENV if k in os.environ}
    env.update(logs.worker_env())
    runtime_env: dict = {"env_vars": {k: v for k, v in env.items() if k not in job_env}}
    if not logs.verbose() and "worker_process_setup_hook" not in job_runtime_env:
        runtime_env["worker_process_setup_hook"] = "conla.logs.quiet_worker"
    return runtime_env


def configure_data_context() -> None:
    """Ray Data settings for this project's short, CPU-bound graphs.

    Per-operator resource reservation keeps part of the CPUs for each downstream operator; on a small
    machine that leaves the decode (or labeling) operator one task at a time (measured: 1.0x the
    single-process loop on 2 cores with it, 1.6x without). Our graphs are a single map stage feeding
    a sink, so nothing downstream can starve.
    """
    import ray

    ctx = ray.data.DataContext.get_current()
    ctx.op_resource_reservation_enabled = False
    ctx.print_on_execution_start = False
    # A task that failed because the object store kept refusing (after the SDK's own retries, see
    # conla.storage) is run again, twice at most; a task whose worker died is rerun by Ray itself.
    ctx.retried_map_errors = ["StoreUnavailable", *storage.TRANSIENT_ERRORS]
    ctx.max_map_retries = 2
    if not logs.interactive() and not logs.verbose():
        # Off a terminal Ray Data logs a block of progress every few seconds per graph; the job's
        # summary says what it read and wrote. On a terminal its tqdm bars stay.
        ctx.enable_progress_bars = False
