"""The application builder of ``serve run`` and ``serve deploy``: ``conla.serve:app``.

    serve run conla.serve:app init_from=/data/runs/bridge/stage3/export --route-prefix /act
    serve run conla.serve:app init_from=models:/conla-policy/3      # a registered MLflow model
    serve run conla.serve:app config=configs/local/serve.yaml replicas.num_replicas=2
    serve deploy configs/serve/policy.yaml        # import_path: conla.serve:app, args: {init_from: ...}

Serve calls :func:`app` with the arguments (``key=value`` strings from ``serve run``, typed values
from a config file's ``args``); they are the ``conla serve`` config's keys: dotted or nested
(``batching.max_batch_size=16``, ``replicas: {autoscaling: {max_replicas: 4}}``), ``init_from`` for
``init.from``, and ``config`` for a YAML file of them underneath. The HTTP host, port and route
prefix are Serve's own there (``serve run --http-host/--route-prefix``, a config's ``http_options``
and ``route_prefix``); the rest is as ``conla serve`` does it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from conla import storage
from conla.config import ConfigError, build, deep_merge, parse_overrides, read_yaml
from conla.serve.config import API_KEY_ENV, ServeConfig, is_loopback

ALIASES = {"init_from": "init.from"}


def app(args: Mapping[str, Any]):
    """The Serve application for ``args`` (see the module docstring); a ConfigError says what is
    wrong before any replica starts."""
    from conla.job import fetch_init
    from conla.serve.checks import check_export
    from conla.serve.deployment import build_app

    cfg = config_from_args(args)
    # init_from=models:/conla-policy/3, runs:/RUN_ID/model or s3://...: downloaded first
    uri = fetch_init(cfg)
    folder, _ = check_export(cfg.init.from_)
    check_serve_host(cfg)
    # A replica on another node copies an export from an object store itself.
    fetched = {cfg.init.from_: uri} if uri and storage.is_remote(uri) else {}
    return build_app(cfg, str(folder), fetched)


def config_from_args(args: Mapping[str, Any] | None) -> ServeConfig:
    """The ServeConfig of builder arguments: ``config`` (a YAML file) < mappings < ``key=value`` strings."""
    args = dict(args or {})
    path = args.pop("config", None)
    nested: dict[str, Any] = {}
    strings: list[str] = []
    for key, value in args.items():
        key = ALIASES.get(str(key), str(key))
        if isinstance(value, str):
            strings.append(f"{key}={value}")  # parsed as YAML, as `conla serve` overrides are
        else:
            for part in reversed(key.split(".")):
                value = {part: value}
            nested = deep_merge(nested, value)
    data = deep_merge(read_yaml(path) if path else {}, nested)
    return build(ServeConfig, deep_merge(data, parse_overrides(strings)))


def check_serve_host(cfg: ServeConfig) -> None:
    """Under ``serve deploy`` (a RayService), Serve already runs when the app is built: refuse a
    proxy that listens beyond loopback when no API key is set, as ``http.host`` is refused."""
    if cfg.resolved_api_key():
        return
    host = _running_proxy_host()
    if host is not None and not is_loopback(host):
        raise ConfigError(
            f"Serve's proxy listens on {host} (http_options.host), beyond this machine, and no API key is "
            f"set: set the env var {API_KEY_ENV} (from a Kubernetes Secret on a RayService) or the "
            "argument api_key, or keep http_options.host at 127.0.0.1"
        )


def _running_proxy_host() -> str | None:
    try:
        from ray.serve.context import _get_global_client  # private: no public query in Ray 2.61

        client = _get_global_client(raise_if_no_controller_running=False)
        return None if client is None else client.http_config.host
    except Exception:
        return None  # not inside a Serve cluster (serve run builds before Serve starts)
