"""``conla serve``: a stage-3 policy over HTTP with Ray Serve, and the client helpers a robot uses.

Every replica loads the export once (``ConLAPolicy.from_pretrained``: plain transformers) and answers
with ``ConLAPolicy.predict_action``, the same greedy decoding (``ConLAPolicy.decode``: autoregressive
over the KV cache, or one parallel pass, as the export was trained) that in-process code gets. It answers
``POST {route_prefix}`` with a JSON object ``{"image": <base64 PNG/JPEG or (H, W, 3) list>,
"instruction": "..."}`` by ``{"action": [7 floats], "gripper": 0 | 1, "latency_ms": ...}``;
``GET {route_prefix}`` says what is served. A bad request gets ``{"error": "..."}`` with status 400
(413 when too large), never a traceback: the robot's client code reads the message, not a log.

The server binds 127.0.0.1 by default and has no authentication: anyone who can reach it can drive
the robot. To expose it, put it behind a proxy that authenticates (docs/serve.md).

- ``config``: ServeConfig and its sections (http, limits, replicas).
- ``checks``: what is checked before Ray starts (the export, the host, the port).
- ``protocol``: the request and answer format, and the request checks.
- ``deployment``: the Serve replica and the app built from the config.
- ``lifecycle``: ``serve_policy``, which starts, prints the URL, blocks and shuts down.
- ``client``: ``encode_image`` and ``request_action`` for the robot.

No module imports Ray or torch at import time, so a robot client can use :func:`encode_image` and
:func:`request_action` with only numpy, OpenCV and requests installed.
"""

from conla.serve.checks import check_serve
from conla.serve.client import ActionRequestError, encode_image, request_action
from conla.serve.config import ServeConfig
from conla.serve.lifecycle import ServedPolicy, serve_policy

__all__ = [
    "ActionRequestError",
    "ServeConfig",
    "ServedPolicy",
    "check_serve",
    "encode_image",
    "request_action",
    "serve_policy",
]
