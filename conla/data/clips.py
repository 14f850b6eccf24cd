"""The records every reader yields: a clip to decode, or a reject that says why an input was skipped."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass
class Clip:
    """One video (or one Bridge trajectory) to decode into frame pairs.

    ``path`` is a video file, or for Bridge (``kind == "frames"``) a folder of ``im_<t>.jpg``.
    ``class_id``/``class_name`` are set when the dataset gives the class (SSv2 templates); otherwise
    the labeler derives them from ``instruction``. ``actions_path`` is Bridge's ``policy_out.pkl``
    (7-D actions, loaded by the decode step and kept for stage 3).

    A manifest row may name a segment of a longer video: ``start``/``end`` in ``segment_unit``
    ("seconds" or "frames"), the clip being the frames of ``[start, end)`` (None: the video's first
    frame / its end). ``action`` is a manifest row's one 7-D action, given to every pair of the clip;
    ``frame_actions`` (a LeRobot episode) holds one 7-D action per frame of the segment, from its first.
    """

    clip_id: str
    dataset: str
    path: str
    kind: str = "video"  # "video" | "frames"
    instruction: str = ""
    class_id: int | None = None
    class_name: str | None = None
    actions_path: str | None = None
    motion_path: str | None = None  # ground-truth motion recorded beside a generated clip
    start: float | None = None
    end: float | None = None
    segment_unit: str = "seconds"  # "seconds" | "frames"
    action: list[float] | None = None
    frame_actions: list[list[float]] | None = None

    def to_row(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Reject:
    """An input that was skipped, with the stage that skipped it and a precise reason."""

    path: str  # the file or folder the reason is about ("" when there is none)
    dataset: str
    stage: str  # "read" | "label" | "decode" | "pair"
    reason: str
    clip_id: str = ""  # "" when the input never got an id (e.g. a malformed annotation entry)

    def to_row(self) -> dict[str, str]:
        return asdict(self)


REJECT_COLUMNS = ["clip_id", "path", "dataset", "stage", "reason"]
