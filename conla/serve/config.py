"""The ``conla serve`` config: the export to serve, its HTTP address, request limits and replicas."""

from __future__ import annotations

import dataclasses
from typing import Literal

from conla.config import InitConfig, RayConfig, Section


@dataclasses.dataclass
class HttpConfig(Section):
    # 127.0.0.1: this machine only. 0.0.0.0 listens on every interface: only behind an authenticating proxy.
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
class ReplicasConfig(Section):
    num_replicas: int = 1  # each holds one copy of the policy
    cpus_per_replica: float = 1.0  # also the replica's torch threads on CPU (at least 1)
    use_gpu: bool = False  # one GPU per replica

    def validate(self) -> None:
        if self.num_replicas < 1:
            raise ValueError(f"num_replicas: must be >= 1, got {self.num_replicas}")
        if self.cpus_per_replica <= 0:
            raise ValueError(f"cpus_per_replica: must be > 0, got {self.cpus_per_replica}")


@dataclasses.dataclass
class ServeConfig(Section):
    init: InitConfig = dataclasses.field(default_factory=InitConfig)  # init.from: the stage-3 export
    http: HttpConfig = dataclasses.field(default_factory=HttpConfig)
    limits: LimitsConfig = dataclasses.field(default_factory=LimitsConfig)
    replicas: ReplicasConfig = dataclasses.field(default_factory=ReplicasConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)
    # Ray Serve's log level: INFO logs one access line per request (method, path, status, time).
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
