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
    """Initialise Ray unless it already is. Returns True when this call started it."""
    import ray

    if ray.is_initialized():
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
    return True
