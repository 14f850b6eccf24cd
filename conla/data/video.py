"""Frame sources behind one interface: decord (default), OpenCV (fallback), and a folder of JPEG frames
(Bridge). Each opens a clip, reports its frame count, frame rate and native size, and returns only the
frames asked for, resized to an exact square, as RGB uint8 ``(n, size, size, 3)``. Both video sources
seek to the frames asked for (decord by its frame index, OpenCV by ``CAP_PROP_POS_FRAMES``), so a
segment of a long video costs its own frames, not the video's.

decord is opened with one decoding thread: its default threading fails on real SSv2 VP9 clips, and the
parallelism comes from running many single-threaded decode tasks in Ray.
"""

from __future__ import annotations

import contextlib
import re
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np


class DecodeError(ValueError):
    """A clip cannot be decoded; the message says why (it becomes a reject row)."""


class FrameSource(Protocol):
    num_frames: int
    width: int
    height: int
    fps: float | None  # the average frame rate; None for a folder of frames

    def get(self, indices: Sequence[int], size: int | None) -> np.ndarray: ...


def _resize(frames: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    interp = cv2.INTER_AREA if frames.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (size, size), interpolation=interp) for f in frames])


def _probe_size(path: str) -> tuple[int, int]:
    """Native (width, height) from the container header, without decoding."""
    cap = cv2.VideoCapture(path)
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()


class DecordSource:
    """decord ``VideoReader`` with one thread; resizing happens inside the decoder when asked."""

    def __init__(self, path: str, size: int | None = None, probed: tuple[int, int] | None = None):
        try:
            import decord
        except ImportError:
            raise DecodeError("decord is not installed (use decode.backend=opencv)") from None
        self.path = path
        self.size = size
        try:
            kwargs = {"width": size, "height": size} if size else {}
            self._reader = decord.VideoReader(path, ctx=decord.cpu(0), num_threads=1, **kwargs)
        except Exception as err:  # decord raises DECORDError (a RuntimeError) with ffmpeg's message
            raise DecodeError(f"decord cannot open the file: {_first_line(err)}") from None
        self.num_frames = len(self._reader)
        self.fps = float(self._reader.get_avg_fps()) or None
        if size:
            self.width, self.height = probed or _probe_size(path)
        else:
            shape = self._reader[0].shape if self.num_frames else (0, 0, 3)
            self.height, self.width = int(shape[0]), int(shape[1])

    def get(self, indices: Sequence[int], size: int | None) -> np.ndarray:
        try:
            frames = self._reader.get_batch(list(indices)).asnumpy()
        except Exception as err:
            raise DecodeError(f"decord failed reading frames {list(indices)}: {_first_line(err)}") from None
        return frames if size == self.size else _resize(frames, size)


class OpenCVSource:
    """OpenCV ``VideoCapture``; frames are read in order from the first one asked for (grab skips
    conversion of unneeded ones).

    Container frame counts are unreliable (WebM often has none), so the frames are counted by
    grabbing them all, which decodes the whole file. ``exact_count=False`` (a segment of a long
    video) takes the container's count when it gives one and counts only when it does not.
    """

    def __init__(self, path: str, size: int | None = None, exact_count: bool = True):
        self.path = path
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise DecodeError("OpenCV cannot open the file (not a video, or an unsupported codec)")
        self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
        count = 0 if exact_count else max(0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        if not count:
            while cap.grab():
                count += 1
        cap.release()
        self.num_frames = count

    def _capture_at(self, first: int) -> cv2.VideoCapture:
        """A capture whose next frame is ``first``: seeked, or read from the start when the seek
        does not land exactly there."""
        cap = cv2.VideoCapture(self.path)
        if first > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, first)
            if int(cap.get(cv2.CAP_PROP_POS_FRAMES)) == first:
                return cap
            cap.release()
            cap = cv2.VideoCapture(self.path)
            for i in range(first):
                if not cap.grab():
                    cap.release()
                    raise DecodeError(f"OpenCV stopped at frame {i} of {self.num_frames}")
        return cap

    def get(self, indices: Sequence[int], size: int | None) -> np.ndarray:
        wanted = sorted(set(indices))
        got: dict[int, np.ndarray] = {}
        cap = self._capture_at(wanted[0] if wanted else 0)
        try:
            for i in range(wanted[0] if wanted else 0, wanted[-1] + 1 if wanted else 0):
                if not cap.grab():
                    raise DecodeError(f"OpenCV stopped at frame {i} of {self.num_frames}")
                if i in wanted:
                    ok, bgr = cap.retrieve()
                    if not ok:
                        raise DecodeError(f"OpenCV cannot decode frame {i}")
                    got[i] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        finally:
            cap.release()
        return _resize(np.stack([got[i] for i in indices]), size)


class FrameFolderSource:
    """A trajectory stored as ``im_<t>.jpg`` files (BridgeData raw layout)."""

    def __init__(self, folder: str, size: int | None = None):
        from conla.data.readers.bridge import frame_files

        try:
            self.files = frame_files(folder)
        except (OSError, ValueError) as err:
            raise DecodeError(str(err)) from None
        self.num_frames = len(self.files)
        self.fps = None
        first = self._read(0)
        self.height, self.width = first.shape[:2]

    def _read(self, t: int) -> np.ndarray:
        from conla import storage

        file = self.files[t]
        if storage.is_remote(file):  # an object in a store: its bytes, decoded in memory
            try:
                data = storage.read_bytes(file)
            except FileNotFoundError:
                raise DecodeError(f"{storage.name(file)}: object not found") from None
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        else:
            bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DecodeError(f"{storage.name(file)} is not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def get(self, indices: Sequence[int], size: int | None) -> np.ndarray:
        frames = [self._read(t) for t in indices]
        shapes = {f.shape for f in frames}
        if len(shapes) > 1:
            from conla import storage

            raise DecodeError(
                f"frames of different sizes in {storage.parent(self.files[0])}: {sorted(shapes)}"
            )
        return _resize(np.stack(frames), size)


@contextlib.contextmanager
def local_video(path: str) -> Iterator[str]:
    """A local path for the video ``path``: the path itself, or for an object in an object store
    (``s3://...``) a spill of its bytes to a temporary file (with the same suffix, which the
    decoders look at), removed afterwards. A missing or empty object is a DecodeError."""
    from conla import storage

    if not storage.is_remote(path):
        yield path
        return
    try:
        data = storage.read_bytes(path)
    except FileNotFoundError:
        raise DecodeError("object not found") from None
    except OSError as err:
        raise DecodeError(f"object cannot be read: {str(err).splitlines()[0][:200]}") from None
    if not data:
        raise DecodeError("file is empty (0 bytes)")
    with tempfile.NamedTemporaryFile(suffix=Path(path).suffix, prefix="conla-spill-") as spill:
        spill.write(data)
        spill.flush()
        try:
            yield spill.name
        except DecodeError as err:  # the reason names the object, not the spill
            raise DecodeError(str(err).replace(spill.name, path)) from None


def check_pixels(width: int, height: int, max_pixels: int | None) -> None:
    if max_pixels is not None and width * height > max_pixels:
        raise DecodeError(f"frames are {width}x{height}, above decode.max_pixels={max_pixels}")


def open_source(
    path: str,
    kind: str = "video",
    backend: str = "decord",
    fallback: bool = True,
    size: int | None = None,
    max_pixels: int | None = None,
    exact_count: bool = True,
) -> FrameSource:
    """Open a clip. With ``fallback``, a file decord cannot open is retried with OpenCV; when both
    fail the error names both reasons. A video whose header claims frames above ``max_pixels`` is
    refused before any frame is decoded. ``exact_count``: see :class:`OpenCVSource`."""
    from conla.logs import quiet_native_stderr

    # FFmpeg (inside decord and OpenCV) prints its own lines about a broken file from C ("EBML header
    # parsing failed", "Read error"); the DecodeError below is the one that says why, in the rejects.
    with quiet_native_stderr():
        source = _open(path, kind, backend, fallback, size, max_pixels, exact_count)
    check_pixels(source.width, source.height, max_pixels)  # decord (or no header size) may only know it now
    return source


def _open(
    path: str,
    kind: str,
    backend: str,
    fallback: bool,
    size: int | None,
    max_pixels: int | None,
    exact_count: bool,
):
    if kind == "frames":
        return FrameFolderSource(path, size)
    p = Path(path)
    if not p.is_file():
        raise DecodeError("file not found")
    if p.stat().st_size == 0:
        raise DecodeError("file is empty (0 bytes)")
    probed = None
    if max_pixels is not None:  # from the container header, before a frame is decoded
        probed = _probe_size(path)
        check_pixels(*probed, max_pixels)
    if backend == "opencv":
        return OpenCVSource(path, size, exact_count)
    try:
        return DecordSource(path, size, probed)
    except DecodeError as first:
        if not fallback:
            raise
        try:
            source = OpenCVSource(path, size, exact_count)
        except DecodeError as second:
            raise DecodeError(f"{first}; OpenCV fallback: {second}") from None
        if source.num_frames == 0:
            raise DecodeError(f"the clip has no frames ({first}; the OpenCV fallback read none)") from None
        return source


def _first_line(err: Exception) -> str:
    """decord's messages carry a timestamp, a C++ source location and the failed check; keep the reason."""
    lines = str(err).strip().splitlines()
    line = lines[-1] if lines else type(err).__name__
    line = re.sub(r"^\[[\d:]+\]\s+\S+:\d+:\s*", "", line)
    line = re.sub(r"Check failed: .*?\(-?\d+ vs\. -?\d+\)\s*", "", line)
    return line.strip()[:300] or type(err).__name__
