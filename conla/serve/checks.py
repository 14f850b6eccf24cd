"""The checks ``conla serve`` runs before Ray starts: the export is a stage-3 policy, the host is an
address of this machine (a warning when it is not loopback: the config has already refused such a
host without an API key) and the port is free."""

from __future__ import annotations

import errno
import ipaddress
import os
import socket
import sys
from pathlib import Path
from typing import Any

from conla.config import ConfigError, RayConfig
from conla.models.policy_export import check_action_export
from conla.serve.config import HttpConfig, ServeConfig


def check_serve(cfg: ServeConfig) -> dict[str, Any]:
    """Everything that can be checked before Ray starts: the export is an action-head policy, the
    host is a bind address of this machine and the port is free. Prints a warning for a host that is
    not loopback (TLS). Returns the resolved export folder, its spec and the URL."""
    folder, spec = check_export(cfg.init.from_)
    addresses = resolve_host(cfg.http.host)
    loopback = all(ipaddress.ip_address(a).is_loopback for a in addresses)
    if not loopback:  # the config refuses this without an API key
        print(
            f"warning: http.host={cfg.http.host} is not a loopback address: requests need the API key, "
            "but plain HTTP sends it (and the frames) unencrypted. Put TLS in front (a reverse proxy, "
            "docs/serve.md) or use an SSH tunnel to http.host=127.0.0.1.",
            file=sys.stderr,
        )
    if _local_cluster(cfg.ray) and not _serve_running():
        # A remote cluster's proxies bind on its own nodes: only a local one can be checked here.
        check_port_free(addresses[0], cfg.http.port, cfg.http.host)
    return {"export": str(folder), "spec": spec, "url": server_url(cfg.http), "loopback": loopback}


def check_export(init_from: str | None) -> tuple[Path, dict[str, Any]]:
    """The resolved export folder and its spec, once it holds a complete action-head policy."""
    return check_action_export(init_from, "serve")


def resolve_host(host: str) -> list[str]:
    """The IP addresses ``host`` names (an IP literal or a name this machine resolves)."""
    try:
        return [str(ipaddress.ip_address(host))]
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        raise ConfigError(
            f"http.host: {host!r} is neither an IP address nor a name this machine resolves; "
            "use 127.0.0.1 (this machine only) or 0.0.0.0 (every interface, behind a proxy)"
        ) from None
    return sorted({str(info[4][0]) for info in infos})


def check_port_free(address: str, port: int, host: str) -> None:
    """Bind ``address:port`` once, as the Serve proxy will; a ConfigError says why it cannot."""
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: TIME_WAIT is fine
        try:
            sock.bind((address, port))
        except OSError as err:
            if err.errno == errno.EADDRNOTAVAIL:
                raise ConfigError(
                    f"http.host: {host} is not an address of this machine; use 127.0.0.1 or 0.0.0.0"
                ) from None
            raise ConfigError(
                f"http.port: cannot listen on {host}:{port} ({err.strerror}); stop what uses it "
                f"or pick another port, e.g. http.port={port + 1}"
            ) from None


def server_url(http: HttpConfig) -> str:
    """The URL a client on this machine uses (an all-interfaces host is reached through loopback)."""
    host = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(http.host, http.host)
    if ":" in host:
        host = f"[{host}]"
    prefix = "" if http.route_prefix == "/" else http.route_prefix
    return f"http://{host}:{http.port}{prefix}"


def _local_cluster(cfg: RayConfig) -> bool:
    return not (cfg.address or os.environ.get("RAY_ADDRESS"))


def _serve_running() -> bool:
    """Whether a Serve controller runs in the connected cluster (its proxy then holds the port)."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return False
    try:
        from ray.serve.context import _get_global_client  # private: no public query in Ray 2.60

        return _get_global_client(raise_if_no_controller_running=False) is not None
    except Exception:
        return True  # unknown: skip the port check rather than refuse a working setup
