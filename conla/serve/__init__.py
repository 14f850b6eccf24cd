"""``conla serve``: a stage-3 policy over HTTP with Ray Serve, and the client helpers a robot uses.

Every replica loads the export once (``ConLAPolicy.from_pretrained``: plain transformers) and answers
with ``ConLAPolicy.predict_actions``, the same greedy decoding (``ConLAPolicy.decode``) that in-process
code gets, on batches of concurrent requests gathered by ``@serve.batch`` (each row equal to
``predict_action`` of its request alone). A FastAPI ingress answers ``POST {route_prefix}`` with a JSON
object ``{"image": <base64 PNG/JPEG or (H, W, 3) list>, "instruction": "..."}`` by
``{"action": [7 floats], "gripper": 0 | 1, "latency_ms": ...}``; ``GET {route_prefix}`` says what is
served, ``{route_prefix}/docs`` and ``/openapi.json`` show the schema. A bad request gets
``{"error": "..."}`` with status 400 (401 without the API key, 413 when too large), never a traceback.

The server binds 127.0.0.1 by default. With an API key (``api_key``, or the env var
``CONLA_SERVE_API_KEY``) every request needs ``Authorization: Bearer <key>``; any other host is refused
without one, before Ray starts (docs/serve.md).

- ``config``: ServeConfig and its sections (http, limits, replicas and autoscaling, batching, api_key).
- ``checks``: what is checked before Ray starts (the export, the host, the port).
- ``protocol``: the request and answer models, and the request checks (Pillow decodes the image).
- ``deployment``: the FastAPI ingress, the Serve replica and the app built from the config.
- ``application``: :func:`app`, the builder of ``serve run conla.serve:app`` and ``serve deploy``.
- ``lifecycle``: ``serve_policy``, which starts, prints the URL, blocks and shuts down.
- ``loadtest``: a bounded load test of a running endpoint.
- ``client``: ``encode_image`` and ``request_action`` for the robot.

No module imported here imports Ray, FastAPI or torch at import time, so a robot client can use
:func:`encode_image` and :func:`request_action` with only numpy, OpenCV and requests installed.
"""

from conla.serve.application import app
from conla.serve.checks import check_serve
from conla.serve.client import ActionRequestError, encode_image, request_action
from conla.serve.config import ServeConfig
from conla.serve.lifecycle import ServedPolicy, serve_policy

__all__ = [
    "ActionRequestError",
    "ServeConfig",
    "ServedPolicy",
    "app",
    "check_serve",
    "encode_image",
    "request_action",
    "serve_policy",
]
