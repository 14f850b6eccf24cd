"""The HTTP API's wire format: the pydantic models of a request, an answer, the info and an error
(what ``/docs`` and ``/openapi.json`` show), and the checks of a request beyond its types: the image
(decoded with Pillow, its sides checked from the header before it is decoded), the instruction's
length. A bad request raises RequestError, which the deployment turns into ``{"error": message}``
with its status."""

from __future__ import annotations

import base64
import binascii
import io
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from conla.serve.config import LimitsConfig

IMAGE_HELP = "base64 PNG/JPEG or (H, W, 3) list of 0-255 ints, RGB"
# What a request holds, as GET describes it to a client.
REQUEST_FORMAT = {"image": IMAGE_HELP, "instruction": "str"}
IMAGE_FORMATS = ("PNG", "JPEG")


class ActionRequest(BaseModel):
    """``POST {route_prefix}``: one camera frame and the task in words. Unknown keys are refused, so a
    misspelt field is not silently ignored."""

    model_config = ConfigDict(extra="forbid")

    image: str | list = Field(
        description="the base64 of a PNG or JPEG file (a `data:image/png;base64,` prefix is allowed), "
        "RGB or grey; or a nested (H, W, 3) list of integers 0-255, RGB. Any size up to "
        "limits.max_image_side a side: the policy resizes it to its input size.",
        examples=["iVBORw0KGgoAAAANSUhEUgAA..."],
    )
    instruction: str = Field(
        description="the task in words, 1 to limits.max_instruction_chars characters",
        examples=["put the spoon in the pot"],
    )


class ActionResponse(BaseModel):
    """The answer to a good request."""

    action: list[float] = Field(
        description="the 7-D action (xyz delta, roll-pitch-yaw delta, gripper): the predicted bins' centres",
        min_length=1,
    )
    gripper: int = Field(description="the last value as 0 or 1 (1: close)", ge=0, le=1)
    latency_ms: float = Field(description="the server's time on the request (decode and predict), in ms")


class ErrorResponse(BaseModel):
    """Every refusal: what was wrong and how to fix it (never a traceback)."""

    error: str
    detail: Any = Field(default=None, description="for a request of the wrong shape: pydantic's errors")


class InfoResponse(BaseModel):
    """``GET {route_prefix}``: what is served."""

    status: str
    policy: str = Field(description="the export folder")
    head: str
    image_size: int = Field(description="the model's input size; any other size is resized")
    action_dims: int
    decoding: str
    limits: dict[str, int]
    batching: dict[str, float]
    auth: bool = Field(description="whether requests need `Authorization: Bearer <key>`")
    served: dict[str, int] = Field(description="this replica's requests, batches and largest batch so far")
    request: dict[str, str]


class RequestError(Exception):
    """A bad request: the status and the message the client gets as ``{"error": message}``."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def body_too_large(limit: int, size: int | str | None = None) -> RequestError:
    what = f"request body of {size} bytes" if size is not None else "request body over the limit"
    return RequestError(413, f"{what}, the limit is {limit} (limits.max_request_bytes)")


# ----------------------------------------------------------------------------- pydantic's errors, in words


MISSING = {
    "instruction": 'instruction: missing; give the task in words, e.g. "put the spoon in the pot"',
    "image": "image: missing; give a base64 PNG or JPEG, or an (H, W, 3) list of 0-255 ints",
}


def validation_message(errors: list[dict[str, Any]]) -> str:
    """FastAPI's RequestValidationError list -> one line that names the field and the fix."""
    messages: list[str] = []
    unknown = sorted(str(e["loc"][-1]) for e in errors if e.get("type") == "extra_forbidden")
    if unknown:
        messages.append(f"unknown keys {unknown}; the request holds only 'image' and 'instruction'")
    for e in errors:
        kind, loc = e.get("type", ""), tuple(e.get("loc", ()))
        field = str(loc[1]) if len(loc) > 1 and loc[0] == "body" else None
        if kind == "extra_forbidden":
            continue
        if kind == "json_invalid":
            text = f'body is not JSON ({e.get("ctx", {}).get("error", e.get("msg"))}); send {{"image": ..., "instruction": ...}}'
        elif field is None or kind == "model_attributes_type":
            got = type(e.get("input")).__name__
            text = f'body must be a JSON object {{"image": ..., "instruction": ...}}, got {got}'
        elif kind == "missing" and field in MISSING:
            text = MISSING[field]
        elif field == "image":
            got = type(e.get("input")).__name__
            text = f"image: must be a base64 string or an (H, W, 3) list, got {got}"
        elif field == "instruction":
            text = f"instruction: must be a string, got {type(e.get('input')).__name__}"
        else:
            text = f"{'.'.join(map(str, loc[1:]))}: {e.get('msg')}"
        if text not in messages:
            messages.append(text)
    return "; ".join(messages) or "the request does not match the schema (see /openapi.json)"


def error_details(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """pydantic's errors without their inputs (an image can be megabytes)."""
    return [{"type": e.get("type"), "loc": list(e.get("loc", ())), "msg": e.get("msg")} for e in errors]


# ----------------------------------------------------------------------------- checks beyond the types


def check_request(request: ActionRequest, limits: LimitsConfig) -> tuple[np.ndarray, str]:
    """A well-typed request -> (RGB uint8 image (H, W, 3), instruction), or a RequestError."""
    return parse_image(request.image, limits), parse_instruction(request.instruction, limits)


def parse_instruction(value: str, limits: LimitsConfig) -> str:
    if not value.strip():
        raise RequestError(400, "instruction: empty; give the task in words")
    if len(value) > limits.max_instruction_chars:
        raise RequestError(
            400,
            f"instruction: {len(value)} characters, the limit is {limits.max_instruction_chars} "
            "(limits.max_instruction_chars)",
        )
    return value


def parse_image(value: str | list, limits: LimitsConfig) -> np.ndarray:
    if isinstance(value, str):
        return decode_image(value, limits)
    return image_from_list(value, limits)


def decode_image(text: str, limits: LimitsConfig) -> np.ndarray:
    """A base64 PNG or JPEG (a ``data:image/...;base64,`` prefix is allowed) -> RGB uint8, decoded
    with Pillow: the header is read and the sides checked first (a small file can hold a huge image),
    then the file is verified and decoded."""
    from PIL import Image, UnidentifiedImageError

    if text.startswith("data:") and "," in text:
        text = text.split(",", 1)[1]
    try:
        data = base64.b64decode("".join(text.split()), validate=True)
    except (binascii.Error, ValueError):
        raise RequestError(400, "image: not valid base64") from None
    try:
        with Image.open(io.BytesIO(data), formats=IMAGE_FORMATS) as im:  # reads the header only
            width, height = im.size
            check_sides(height, width, limits)
            im.verify()  # PNG: every chunk's CRC; JPEG: the markers
        with Image.open(io.BytesIO(data), formats=IMAGE_FORMATS) as im:  # verify() used the first up
            rgb = np.array(im.convert("RGB"))  # a copy: writable, as torch wants
    except RequestError:
        raise
    except UnidentifiedImageError:
        raise RequestError(400, "image: not a PNG or JPEG (base64 of the file's bytes is expected)") from None
    except Image.DecompressionBombError:
        raise RequestError(
            413,
            f"image: too many pixels, the limit is {limits.max_image_side} a side (limits.max_image_side)",
        ) from None
    except (OSError, SyntaxError, ValueError, EOFError) as err:
        raise RequestError(400, f"image: the PNG/JPEG data is corrupt and does not decode ({err})") from None
    check_sides(rgb.shape[0], rgb.shape[1], limits)
    return rgb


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
