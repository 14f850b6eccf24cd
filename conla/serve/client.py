"""The robot's side of the HTTP API: encode a frame and ask the server for the next action. Needs
only numpy, OpenCV and requests (neither Ray nor torch)."""

from __future__ import annotations

import base64
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import requests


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


def auth_headers(api_key: str | None) -> dict[str, str]:
    """The header a server with an API key wants (none without a key)."""
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def request_action(
    url: str,
    image: np.ndarray,
    instruction: str,
    timeout: float = 10.0,
    session: requests.Session | None = None,
    api_key: str | None = None,
) -> np.ndarray:
    """POST one RGB frame and an instruction; the 7-D action (float64). Pass a ``requests.Session``
    in a control loop to keep the connection open between steps, and ``api_key`` when the server
    has one (sent as ``Authorization: Bearer <key>``)."""
    import requests

    payload = {"image": encode_image(image), "instruction": instruction}
    response = (session or requests).post(url, json=payload, timeout=timeout, headers=auth_headers(api_key))
    try:
        data = response.json()
    except ValueError:
        data = {"error": response.text[:200]}
    if response.status_code != 200:
        # {"error": ...} from conla serve; {"detail": ...} from a FastAPI app in front of it.
        message = data.get("error", data.get("detail", data)) if isinstance(data, dict) else data
        raise ActionRequestError(response.status_code, str(message))
    return np.asarray(data["action"], dtype=np.float64)
