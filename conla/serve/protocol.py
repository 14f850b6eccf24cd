"""The HTTP API's wire format: what a request holds and how it is read and checked (body size, JSON,
image headers and sides, instruction), and what an answer holds. A bad request raises RequestError,
which the deployment turns into ``{"error": message}`` with its status."""

from __future__ import annotations

import base64
import binascii
import json
import struct
from typing import TYPE_CHECKING, Any

import numpy as np

from conla.serve.config import LimitsConfig

if TYPE_CHECKING:
    from starlette.requests import Request

REQUEST_KEYS = ("image", "instruction")
# What a request holds, as GET describes it to a client.
REQUEST_FORMAT = {
    "image": "base64 PNG/JPEG or (H, W, 3) list of 0-255 ints, RGB",
    "instruction": "str",
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8"


class RequestError(Exception):
    """A bad request: the status and the message the client gets as ``{"error": message}``."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def body_too_large(limit: int) -> RequestError:
    return RequestError(413, f"request body over {limit} bytes (limits.max_request_bytes)")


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
            raise body_too_large(limit)
        chunks.append(chunk)
    return b"".join(chunks)


def parse_request(body: bytes, limits: LimitsConfig) -> tuple[np.ndarray, str]:
    """The request body -> (RGB uint8 image (H, W, 3), instruction), or a RequestError."""
    if len(body) > limits.max_request_bytes:
        raise body_too_large(limits.max_request_bytes)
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


def action_response(action: np.ndarray, latency_ms: float) -> dict[str, Any]:
    """The answer to a good request: the action, its gripper as 0 or 1, and the server's latency."""
    values = [float(v) for v in action]
    return {"action": values, "gripper": int(round(values[-1])), "latency_ms": latency_ms}
