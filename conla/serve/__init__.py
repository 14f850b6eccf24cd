"""Serving a stage-3 policy over HTTP (Ray Serve) and the client helpers a robot uses."""

from conla.serve.app import (
    ActionRequestError,
    ServeConfig,
    ServedPolicy,
    check_serve,
    encode_image,
    request_action,
    serve_policy,
)

__all__ = [
    "ActionRequestError",
    "ServeConfig",
    "ServedPolicy",
    "check_serve",
    "encode_image",
    "request_action",
    "serve_policy",
]
