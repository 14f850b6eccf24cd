"""Connecting to Ray the same way in every job: an existing cluster (``ray job submit`` sets
RAY_ADDRESS; or ``ray.address`` in the config) or a local one started on demand."""

from __future__ import annotations

import json
import logging
import os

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
    job_env = (job_config.get("runtime_env") or {}).get("env_vars") or {}
    env_vars = {k: os.environ[k] for k in PASSTHROUGH_ENV if k in os.environ and k not in job_env}
    address = cfg.address or os.environ.get("RAY_ADDRESS")
    kwargs = {"runtime_env": {"env_vars": env_vars}} if env_vars else {}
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
