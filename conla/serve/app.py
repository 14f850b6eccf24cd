"""``conla serve``: a stage-3 policy over HTTP with Ray Serve, for a robot client.

Run with::

    conla serve -c configs/local/serve.yaml [key=value ...]

Every replica loads the export once (``ConLAPolicy.from_pretrained``: plain transformers) and answers
with ``ConLAPolicy.predict_action``, the same greedy decoding (``ConLAPolicy.decode``: autoregressive
over the KV cache, or one parallel pass, as the export was trained) that in-process code gets. It answers
``POST {route_prefix}`` with a JSON object ``{"image": <base64 PNG/JPEG or (H, W, 3) list>,
"instruction": "..."}`` by ``{"action": [7 floats], "gripper": 0 | 1, "latency_ms": ...}``;
``GET {route_prefix}`` says what is served. A bad request gets ``{"error": "..."}`` with status 400
(413 when too large), never a traceback: the robot's client code reads the message, not a log.

The server binds 127.0.0.1 by default and has no authentication: anyone who can reach it can drive
the robot. To expose it, put it behind a proxy that authenticates (docs/serve.md).

This module imports neither Ray nor torch at import time, so a robot client can use
:func:`encode_image` and :func:`request_action` with only numpy, OpenCV and requests installed.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import dataclasses
import errno
import ipaddress
import json
import logging
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from conla.config import ConfigError, InitConfig, RayConfig, Section, UserError

if TYPE_CHECKING:
    import requests
    from starlette.requests import Request
    from starlette.responses import JSONResponse

APP_NAME = "conla-policy"
DEPLOYMENT_NAME = "ConLAPolicy"
REQUEST_KEYS = ("image", "instruction")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8"
# The files `ConLAPolicy.from_pretrained` reads for an action-head export (policy.json is checked apart);
# an autoregressive export also has its fed-back token embeddings.
EXPORT_FILES = ("vlm/config.json", "head.pt", "action_bins.json")
AUTOREGRESSIVE_FILES = ("feedback.pt",)

logger = logging.getLogger("ray.serve")


# ----------------------------------------------------------------------------- config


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


# ----------------------------------------------------------------------------- checks before Ray starts


def check_serve(cfg: ServeConfig) -> dict[str, Any]:
    """Everything that can be checked before Ray starts: the export is an action-head policy, the
    host is a bind address of this machine and the port is free. Prints a warning for a host that is
    not loopback. Returns the resolved export folder, its spec and the URL."""
    from conla.models.policy import PolicyLoadError, read_policy_spec

    if not cfg.init.from_:
        raise ConfigError("init.from: give the policy export folder of `conla stage3` (<output.dir>/export)")
    folder = Path(cfg.init.from_).expanduser().resolve()
    if not folder.is_dir():
        raise ConfigError(f"init.from: {folder} does not exist; give the export/ folder of `conla stage3`")
    try:
        payload = read_policy_spec(folder)
    except PolicyLoadError as err:
        raise ConfigError(f"init.from: {err}") from None
    head = payload.get("spec", {}).get("head")
    if head != "action":
        raise ConfigError(
            f"init.from: {folder} is a policy with a {head!r} head (a stage-2 export): it predicts latent "
            "action tokens, not robot actions; finetune it with `conla stage3` and serve that export"
        )
    # An export from before `decoding` was recorded was trained (and loads) as parallel.
    decoding = payload.get("spec", {}).get("decoding", "parallel")
    needed = EXPORT_FILES + (AUTOREGRESSIVE_FILES if decoding == "autoregressive" else ())
    missing = [name for name in needed if not (folder / name).is_file()]
    if missing:
        raise ConfigError(f"init.from: {folder} lacks {', '.join(missing)}; export the policy again")
    addresses = resolve_host(cfg.http.host)
    if not all(ipaddress.ip_address(a).is_loopback for a in addresses):
        print(
            f"warning: http.host={cfg.http.host} is not a loopback address: anyone who can reach this "
            "machine can send actions to the robot, and the server has no authentication. Put it behind "
            "an authenticating proxy (docs/serve.md) or use http.host=127.0.0.1.",
            file=sys.stderr,
        )
    if _local_cluster(cfg.ray) and not _serve_running():
        # A remote cluster's proxies bind on its own nodes: only a local one can be checked here.
        check_port_free(addresses[0], cfg.http.port, cfg.http.host)
    return {
        "export": str(folder),
        "spec": payload["spec"],
        "url": server_url(cfg.http),
        "loopback": all(ipaddress.ip_address(a).is_loopback for a in addresses),
    }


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


# ----------------------------------------------------------------------------- request validation


class RequestError(Exception):
    """A bad request: the status and the message the client gets as ``{"error": message}``."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def parse_request(body: bytes, limits: LimitsConfig) -> tuple[np.ndarray, str]:
    """The request body -> (RGB uint8 image (H, W, 3), instruction), or a RequestError."""
    if len(body) > limits.max_request_bytes:
        raise RequestError(
            413, f"request body over {limits.max_request_bytes} bytes (limits.max_request_bytes)"
        )
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise RequestError(
            400, f'body is not JSON ({err}); send {{"image": ..., "instruction": ...}}'
        ) from None
    if not isinstance(data, dict):
        raise RequestError(
            400, f'body must be a JSON object {{"image": ..., "instruction": ...}}, got {type(data).__name__}'
        )
    unknown = sorted(set(data) - set(REQUEST_KEYS))
    if unknown:
        raise RequestError(400, f"unknown keys {unknown}; the request holds only 'image' and 'instruction'")
    return parse_image(data.get("image"), limits), parse_instruction(data.get("instruction"), limits)


def parse_instruction(value: Any, limits: LimitsConfig) -> str:
    if value is None:
        raise RequestError(
            400, 'instruction: missing; give the task in words, e.g. "put the spoon in the pot"'
        )
    if not isinstance(value, str):
        raise RequestError(400, f"instruction: must be a string, got {type(value).__name__}")
    if not value.strip():
        raise RequestError(400, "instruction: empty; give the task in words")
    if len(value) > limits.max_instruction_chars:
        raise RequestError(
            400,
            f"instruction: {len(value)} characters, the limit is {limits.max_instruction_chars} "
            "(limits.max_instruction_chars)",
        )
    return value


def parse_image(value: Any, limits: LimitsConfig) -> np.ndarray:
    if value is None:
        raise RequestError(
            400, "image: missing; give a base64 PNG or JPEG, or an (H, W, 3) list of 0-255 ints"
        )
    if isinstance(value, str):
        return decode_image(value, limits)
    if isinstance(value, list):
        return image_from_list(value, limits)
    raise RequestError(
        400, f"image: must be a base64 string or an (H, W, 3) list, got {type(value).__name__}"
    )


def decode_image(text: str, limits: LimitsConfig) -> np.ndarray:
    """A base64 PNG or JPEG (a ``data:image/...;base64,`` prefix is allowed) -> RGB uint8."""
    import cv2

    if text.startswith("data:") and "," in text:
        text = text.split(",", 1)[1]
    try:
        data = base64.b64decode("".join(text.split()), validate=True)
    except (binascii.Error, ValueError):
        raise RequestError(400, "image: not valid base64") from None
    size = image_header_size(data)
    if size is None:
        raise RequestError(400, "image: not a PNG or JPEG (base64 of the file's bytes is expected)")
    check_sides(size[1], size[0], limits)  # before decoding: a small file can hold a huge image
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RequestError(400, "image: the PNG/JPEG data is corrupt and does not decode")
    check_sides(bgr.shape[0], bgr.shape[1], limits)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def image_header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header, or None when ``data`` is neither."""
    if data.startswith(PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        return struct.unpack(">II", data[16:24])
    if not data.startswith(JPEG_MAGIC):
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            if i + 9 > len(data):
                return None
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height
        i += 2 + length
    return None


def image_from_list(value: list, limits: LimitsConfig) -> np.ndarray:
    """A nested (H, W, 3) list of ints 0-255 -> RGB uint8."""
    try:
        array = np.asarray(value)
    except (ValueError, OverflowError):
        raise RequestError(
            400, "image: the nested list is ragged; give (H, W, 3) rows of equal length"
        ) from None
    if array.ndim != 3 or array.shape[2] != 3:
        raise RequestError(400, f"image: a nested list must be (H, W, 3) RGB, got shape {list(array.shape)}")
    if array.dtype.kind not in "iu":
        raise RequestError(400, "image: a nested list must hold integers 0-255")
    if array.size and (array.min() < 0 or array.max() > 255):
        raise RequestError(400, "image: values must be in 0-255")
    check_sides(array.shape[0], array.shape[1], limits)
    return array.astype(np.uint8)


def check_sides(height: int, width: int, limits: LimitsConfig) -> None:
    if height < 1 or width < 1:
        raise RequestError(400, f"image: empty ({width}x{height})")
    if max(height, width) > limits.max_image_side:
        raise RequestError(
            413,
            f"image: {width}x{height} pixels, the limit is {limits.max_image_side} a side "
            "(limits.max_image_side); resize it on the client",
        )


# ----------------------------------------------------------------------------- the deployment


class PolicyServer:
    """A Serve replica: the policy loaded once; POST predicts, GET describes."""

    def __init__(self, export: str, limits: LimitsConfig, use_gpu: bool = False, cpus: float = 1.0):
        import torch

        from conla.models.policy import ConLAPolicy

        if not use_gpu:
            torch.set_num_threads(max(1, int(cpus)))  # the replica's CPU reservation, no more
        self.export = export
        self.limits = limits
        self.policy = ConLAPolicy.from_pretrained(export, device="cuda" if use_gpu else "cpu")
        self.lock = threading.Lock()  # one prediction at a time: parallelism comes from replicas

    def info(self) -> dict[str, Any]:
        return {
            "status": "ok",
            "policy": self.export,
            "head": self.policy.spec.head,
            "image_size": self.policy.image_size,
            "action_dims": self.policy.spec.num_tokens,
            "decoding": self.policy.spec.decoding,
            "limits": dataclasses.asdict(self.limits),
            "request": {
                "image": "base64 PNG/JPEG or (H, W, 3) list of 0-255 ints, RGB",
                "instruction": "str",
            },
        }

    def predict(self, image: np.ndarray, instruction: str) -> np.ndarray:
        # predict_action, not a decoding of the server's own: served and in-process actions are the same.
        with self.lock:
            return self.policy.predict_action(image, instruction)

    async def __call__(self, request: Request) -> JSONResponse:
        from starlette.responses import JSONResponse

        start = time.perf_counter()
        try:
            path, root = request.scope.get("path", ""), request.scope.get("root_path", "")
            if path.startswith(root) and path[len(root) :] not in ("", "/"):
                return JSONResponse({"error": f"no such path {path}; use {root or '/'}"}, status_code=404)
            if request.method == "GET":
                return JSONResponse(self.info())
            if request.method != "POST":
                return JSONResponse(
                    {"error": f"method {request.method} not allowed; POST an action request or GET the info"},
                    status_code=405,
                    headers={"Allow": "GET, POST"},
                )
            body = await read_body(request, self.limits.max_request_bytes)
            image, instruction = parse_request(body, self.limits)
            action = await asyncio.to_thread(self.predict, image, instruction)
        except RequestError as err:
            return JSONResponse({"error": err.message}, status_code=err.status)
        except Exception as err:  # never a traceback to the client; the replica log has it
            logger.exception("conla serve: request failed")
            return JSONResponse(
                {"error": f"internal error ({type(err).__name__}); see the server log"}, status_code=500
            )
        values = [float(v) for v in action]
        return JSONResponse(
            {
                "action": values,
                "gripper": int(round(values[-1])),
                "latency_ms": (time.perf_counter() - start) * 1000.0,
            }
        )


async def read_body(request: Request, limit: int) -> bytes:
    """The body, read no further than ``limit`` bytes (a declared Content-Length over it is refused unread)."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.strip().isdigit():
            raise RequestError(400, f"Content-Length {declared!r} is not a number")
        if int(declared) > limit:
            raise RequestError(
                413, f"request body of {declared} bytes, the limit is {limit} (limits.max_request_bytes)"
            )
    chunks, total = [], 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > limit:
            raise RequestError(413, f"request body over {limit} bytes (limits.max_request_bytes)")
        chunks.append(chunk)
    return b"".join(chunks)


# ----------------------------------------------------------------------------- serving


@dataclasses.dataclass
class ServedPolicy:
    """A running Serve app: where it answers, and how to stop it."""

    url: str
    export: str
    config: ServeConfig
    started_ray: bool = False

    def curl_example(self) -> str:
        return (
            'printf \'{"instruction": "put the spoon in the pot", "image": "%s"}\' '
            f"\"$(base64 < frame.png | tr -d '\\n')\" | curl -s {self.url} "
            "-H 'Content-Type: application/json' --data-binary @-"
        )

    def describe(self) -> str:
        r = self.config.replicas
        return "\n".join(
            [
                f"serving {self.export} at {self.url} ({r.num_replicas} replica(s), "
                f"{r.cpus_per_replica} CPU{', 1 GPU' if r.use_gpu else ''} each)",
                f"  info:   curl -s {self.url}",
                f"  action: {self.curl_example()}",
                "  python: from conla.serve import request_action; "
                f"request_action({self.url!r}, rgb_frame, 'put the spoon in the pot')",
            ]
        )

    def shutdown(self) -> None:
        """Stop Serve (its controller, proxies and replicas), and Ray when serving started it."""
        import ray
        from ray import serve

        serve.shutdown()
        if self.started_ray:
            ray.shutdown()


def build_app(cfg: ServeConfig, export: str):
    """The Serve application: the deployment with the config's replicas and resources bound in."""
    from ray import serve

    r = cfg.replicas
    deployment = serve.deployment(
        PolicyServer,
        name=DEPLOYMENT_NAME,
        num_replicas=r.num_replicas,
        ray_actor_options={"num_cpus": r.cpus_per_replica, "num_gpus": 1 if r.use_gpu else 0},
        max_constructor_retry_count=3,  # a policy that fails to load fails fast, not 20 times
    )
    return deployment.bind(export, cfg.limits, r.use_gpu, r.cpus_per_replica)


def serve_policy(cfg: ServeConfig, blocking: bool = True) -> ServedPolicy:
    """Start Serve and the policy app; print the URL and a curl example. ``blocking``: serve until
    Ctrl-C, then shut Serve down. Otherwise return at once; call ``.shutdown()`` on the result."""
    from ray import serve

    from conla.ray_utils import ensure_ray

    info = check_serve(cfg)
    started_ray = ensure_ray(cfg.ray)
    logging_config = {"log_level": cfg.log_level}
    serve.start(http_options={"host": cfg.http.host, "port": cfg.http.port}, logging_config=logging_config)
    _check_serve_http(cfg.http)
    serve.run(
        build_app(cfg, info["export"]),
        name=APP_NAME,
        route_prefix=cfg.http.route_prefix,
        logging_config=logging_config,
    )
    served = ServedPolicy(url=info["url"], export=info["export"], config=cfg, started_ray=started_ray)
    print(served.describe(), flush=True)
    if not blocking:
        return served
    print("Ctrl-C stops the server.", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("stopping the server", flush=True)
    finally:
        served.shutdown()
    return served


def _check_serve_http(http: HttpConfig) -> None:
    """Serve keeps the HTTP options it first started with: refuse to report a URL it does not serve."""
    try:
        from ray.serve.context import _get_global_client  # private: no public query in Ray 2.60

        current = _get_global_client().http_config
        host, port = current.host, current.port
    except Exception:
        return
    if (host, port) != (http.host, http.port):
        raise UserError(
            f"Ray Serve already runs in this cluster on {host}:{port}, and its HTTP address cannot change "
            f"while it runs; use http.host={host} http.port={port}, or stop it first (`serve shutdown`)"
        )


# ----------------------------------------------------------------------------- client


class ActionRequestError(RuntimeError):
    """The server refused a request (or could not answer): the status and its error message."""

    def __init__(self, status: int, message: str):
        super().__init__(f"{status}: {message}")
        self.status = status
        self.message = message


def encode_image(image: np.ndarray) -> str:
    """An RGB uint8 (H, W, 3) image -> base64 PNG text, as the server expects (lossless)."""
    import cv2

    frame = np.asarray(image)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"image must be RGB uint8 (H, W, 3), got {frame.dtype} {frame.shape}")
    ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return base64.b64encode(png.tobytes()).decode("ascii")


def request_action(
    url: str,
    image: np.ndarray,
    instruction: str,
    timeout: float = 10.0,
    session: requests.Session | None = None,
) -> np.ndarray:
    """POST one RGB frame and an instruction; the 7-D action (float64). Pass a ``requests.Session``
    in a control loop to keep the connection open between steps."""
    import requests

    payload = {"image": encode_image(image), "instruction": instruction}
    response = (session or requests).post(url, json=payload, timeout=timeout)
    try:
        data = response.json()
    except ValueError:
        data = {"error": response.text[:200]}
    if response.status_code != 200:
        raise ActionRequestError(response.status_code, str(data.get("error", data)))
    return np.asarray(data["action"], dtype=np.float64)
