"""The ``conla serve`` config: the export to serve, its HTTP address, request limits, replicas
(fixed or autoscaled), batching and the API key."""

from __future__ import annotations

import dataclasses
import ipaddress
import os
from typing import Literal

from conla.config import InitConfig, RayConfig, Section


@dataclasses.dataclass
class HttpConfig(Section):
    # 127.0.0.1: this machine only. Any other address (0.0.0.0: every interface) needs api_key.
    host: str = "127.0.0.1"
    port: int = 8000
    route_prefix: str = "/act"

    def validate(self) -> None:
        if not self.host.strip():
            raise ValueError("host: must not be empty; use 127.0.0.1 (this machine only)")
        if "://" in self.host or "/" in self.host:
            raise ValueError(f"host: give an address or name without scheme or path, got {self.host!r}")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"port: must be in 1..65535, got {self.port}")
        prefix = self.route_prefix
        if not prefix.startswith("/") or (prefix != "/" and prefix.endswith("/")) or "{" in prefix:
            raise ValueError(
                f"route_prefix: must start with '/', not end with '/' and hold no braces, got {prefix!r} (e.g. /act)"
            )


@dataclasses.dataclass
class LimitsConfig(Section):
    max_request_bytes: int = 8 * 1024 * 1024  # whole request body; larger gets 413
    max_image_side: int = 1024  # pixels, either side; the policy resizes to its own input size anyway
    max_instruction_chars: int = 512

    def validate(self) -> None:
        if self.max_request_bytes < 1024:
            raise ValueError(f"max_request_bytes: must be >= 1024, got {self.max_request_bytes}")
        if self.max_image_side < 1:
            raise ValueError(f"max_image_side: must be >= 1, got {self.max_image_side}")
        if self.max_instruction_chars < 1:
            raise ValueError(f"max_instruction_chars: must be >= 1, got {self.max_instruction_chars}")


@dataclasses.dataclass
class AutoscalingConfig(Section):
    """Ray Serve's ``autoscaling_config``: replicas between min and max, added or removed to keep
    about ``target_ongoing_requests`` requests in flight per replica."""

    min_replicas: int = 1  # 0 lets the app scale to zero (the first request then waits for a replica)
    max_replicas: int = 2
    target_ongoing_requests: float = 2.0

    def validate(self) -> None:
        if self.min_replicas < 0:
            raise ValueError(f"min_replicas: must be >= 0, got {self.min_replicas}")
        if self.max_replicas < max(1, self.min_replicas):
            raise ValueError(
                f"max_replicas: must be >= 1 and >= min_replicas ({self.min_replicas}), "
                f"got {self.max_replicas}"
            )
        if self.target_ongoing_requests <= 0:
            raise ValueError(f"target_ongoing_requests: must be > 0, got {self.target_ongoing_requests}")


@dataclasses.dataclass
class ReplicasConfig(Section):
    num_replicas: int = 1  # each holds one copy of the policy; leave at 1 with autoscaling
    cpus_per_replica: float = 1.0  # also the replica's torch threads on CPU (at least 1)
    use_gpu: bool = False  # one GPU per replica
    # null: num_replicas, fixed. Set: Serve adds and removes replicas with the load (autoscaling_config).
    autoscaling: AutoscalingConfig | None = None

    def validate(self) -> None:
        if self.num_replicas < 1:
            raise ValueError(f"num_replicas: must be >= 1, got {self.num_replicas}")
        if self.cpus_per_replica <= 0:
            raise ValueError(f"cpus_per_replica: must be > 0, got {self.cpus_per_replica}")
        if self.autoscaling is not None and self.num_replicas != 1:
            raise ValueError(
                f"num_replicas: {self.num_replicas} with autoscaling set; give either a fixed num_replicas "
                "or autoscaling.min_replicas / max_replicas, not both"
            )

    def deployment_options(self) -> dict:
        """``num_replicas`` or ``autoscaling_config``, as ``serve.deployment`` takes them."""
        if self.autoscaling is None:
            return {"num_replicas": self.num_replicas}
        return {"autoscaling_config": dataclasses.asdict(self.autoscaling)}


@dataclasses.dataclass
class BatchingConfig(Section):
    """``@serve.batch``: a replica gathers up to ``max_batch_size`` requests, waiting at most
    ``batch_wait_timeout_s`` after the first, and predicts them in one forward."""

    max_batch_size: int = 8  # 1: unbatched, one request a forward
    batch_wait_timeout_s: float = 0.005  # the most a lone request waits for company

    def validate(self) -> None:
        if not 1 <= self.max_batch_size <= 256:
            raise ValueError(f"max_batch_size: must be in 1..256 (1: unbatched), got {self.max_batch_size}")
        if not 0 <= self.batch_wait_timeout_s <= 1:
            raise ValueError(
                f"batch_wait_timeout_s: must be in 0..1 seconds, got {self.batch_wait_timeout_s}"
            )


@dataclasses.dataclass
class ServeConfig(Section):
    init: InitConfig = dataclasses.field(default_factory=InitConfig)  # init.from: the stage-3 export
    http: HttpConfig = dataclasses.field(default_factory=HttpConfig)
    limits: LimitsConfig = dataclasses.field(default_factory=LimitsConfig)
    replicas: ReplicasConfig = dataclasses.field(default_factory=ReplicasConfig)
    batching: BatchingConfig = dataclasses.field(default_factory=BatchingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)
    # Ray Serve's log level: INFO logs one access line per request (method, path, status, time).
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    # Set (here or in the env var CONLA_SERVE_API_KEY): every request needs `Authorization: Bearer <key>`.
    # Needed for any http.host that is not loopback. Never saved or printed (--print-config masks it).
    api_key: str = ""

    def validate(self) -> None:
        if self.api_key != self.api_key.strip():
            raise ValueError("api_key: has leading or trailing spaces; give the key alone")
        if not self.resolved_api_key() and not is_loopback(self.http.host):
            raise ValueError(
                f"http.host: {self.http.host} is not a loopback address, so anyone who can reach this machine "
                f"could move the robot, and no API key is set: set api_key (or the env var {API_KEY_ENV}), "
                "which every request must then send as `Authorization: Bearer <key>`, or keep "
                "http.host=127.0.0.1 behind an SSH tunnel or an authenticating proxy (docs/serve.md)"
            )

    def resolved_api_key(self) -> str:
        """``api_key``, else the env var CONLA_SERVE_API_KEY, else "" (no authentication)."""
        return self.api_key or os.environ.get(API_KEY_ENV, "").strip()


API_KEY_ENV = "CONLA_SERVE_API_KEY"


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine: a loopback IP literal or ``localhost``. Any other
    name counts as reachable from outside (it is not resolved here: checks.py resolves it)."""
    if host.strip().lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
