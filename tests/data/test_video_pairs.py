"""Decoding (decord, OpenCV fallback, JPEG folders) and pair sampling."""

from __future__ import annotations

import re

import numpy as np
import pytest

from conla.data.config import DecodeConfig, PairsConfig
from conla.data.frames import decode_frame, encode_frame
from conla.data.pairs import ShortClipError, clip_to_pairs, effective_interval, pair_starts
from conla.data.video import DecodeError, DecordSource, OpenCVSource, open_source
from tests.conftest import real_data

# (file under ../shared/data, frames, width, height): the real clips at their true sizes.
REAL_VIDEOS = [
    ("ssv2/webm_clips/task5/0.webm", 52, 427, 240),
    ("ssv2/webm_clips/task5/2.webm", 47, 427, 240),
    ("ssv2/webm_clips/task41/1.webm", 58, 427, 240),
    ("ssv2/webm_clips/task41/0.webm", 154, 1080, 1920),  # portrait phone clip with an audio track
    ("ssv2/webm_clips/task93/0.webm", 107, 1920, 1080),
    ("bridge/real_videos/bridge_real_1.mp4", 37, 640, 480),  # H.264
]


@pytest.mark.parametrize("backend", [DecordSource, OpenCVSource])
@pytest.mark.parametrize(("name", "frames", "width", "height"), REAL_VIDEOS)
def test_real_clips_decode_at_true_size(backend, name, frames, width, height):
    source = backend(str(real_data(*name.split("/"))))
    assert (source.num_frames, source.width, source.height) == (frames, width, height)
    native = source.get([0, frames - 1], None)
    assert native.shape == (2, height, width, 3) and native.dtype == np.uint8
    assert native.std() > 5  # real picture content, not a blank frame
    assert source.get([3], 64).shape == (1, 64, 64, 3)


def test_backends_agree_on_pixels():
    path = str(real_data("ssv2", "webm_clips", "task5", "0.webm"))
    a = DecordSource(path).get([0, 20], 64).astype(float)
    b = OpenCVSource(path).get([0, 20], 64).astype(float)
    assert np.abs(a - b).mean() < 8  # same frames (resampling differs a little)


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"", "file is empty (0 bytes)"),
        (b"this is not a video" * 10, "decord cannot open the file"),
    ],
)
def test_bad_files_give_reasons(tmp_path, content, reason):
    path = tmp_path / "bad.webm"
    path.write_bytes(content)
    with pytest.raises(DecodeError, match=re.escape(reason)):
        open_source(str(path))
    with pytest.raises(DecodeError, match="file not found"):
        open_source(str(tmp_path / "missing.webm"))


def test_pair_starts():
    assert pair_starts(48, 30, 4) == [0, 6, 11, 17]
    assert pair_starts(31, 30, 4) == [0]
    assert pair_starts(30, 30, 4) == []
    assert pair_starts(10, 5, 10) == [0, 1, 2, 3, 4]
    random = pair_starts(100, 30, 5, "random", seed=3)
    assert random == pair_starts(100, 30, 5, "random", seed=3) and len(set(random)) == 5
    assert all(t + 30 < 100 for t in random)


@pytest.mark.parametrize(("frames", "k"), [(48, 30), (31, 30), (45, 30), (37, 5), (6, 5), (10, 1)])
def test_pair_starts_all_is_every_valid_start(frames, k):
    starts = pair_starts(frames, k, "all")
    assert len(starts) == frames - k
    assert starts == list(range(frames - k))  # consecutive, from the first frame
    assert starts[-1] + k == frames - 1  # the last pair ends on the last frame
    assert pair_starts(frames, k, "all", "random", seed=7) == starts  # sampling has nothing to choose
    assert pair_starts(k, k, "all") == []  # no frame pair k apart


def test_short_clip_rule():
    assert effective_interval(31, 30) == 30
    with pytest.raises(ShortClipError, match="clip has 30 frames, needs at least 31 for frame interval 30"):
        effective_interval(30, 30)
    assert effective_interval(12, 30, "shrink", min_interval=5) == 11
    with pytest.raises(ShortClipError, match="needs at least 6"):
        effective_interval(5, 30, "shrink", min_interval=5)


@pytest.mark.parametrize("fmt", ["raw", "jpeg"])
def test_frame_encoding_round_trip(fmt):
    rng = np.random.default_rng(0)
    frame = (rng.random((32, 32, 3)) * 8 + np.linspace(0, 200, 32)[None, :, None]).astype(np.uint8)
    back = decode_frame(encode_frame(frame, fmt), fmt, 32, 32)
    assert back.shape == frame.shape
    assert np.abs(back.astype(int) - frame).mean() < (0.01 if fmt == "raw" else 6)


def test_real_bridge_trajectory_to_pairs():
    traj = real_data(
        "bridge",
        "raw_sample",
        "toysink2_bww",
        "put_carrot_on_plate",
        "2021-01-01_00-00-00",
        "raw",
        "traj_group0",
        "traj0",
    )
    clip = {
        "clip_id": "t0",
        "dataset": "bridge",
        "path": str(traj / "images0"),
        "kind": "frames",
        "instruction": "put carrot on plate",
        "class_id": 0,
        "class_name": "put/onto",
        "actions_path": str(traj / "policy_out.pkl"),
    }
    rows = clip_to_pairs(clip, "bridge", PairsConfig(size=32, per_clip=10), DecodeConfig())
    assert [(r["index_t"], r["index_tk"]) for r in rows] == [(t, t + 5) for t in range(5)]  # 10 frames, k = 5
    from conla.data.readers.bridge import load_actions

    actions = load_actions(traj / "policy_out.pkl")
    assert all(np.allclose(r["action"], actions[r["index_t"]]) for r in rows)
    frame = decode_frame(rows[0]["frame_t"], "raw", 32, 32)
    assert frame.shape == (32, 32, 3) and frame.std() > 5


def test_all_pairs_of_a_real_clip_decode_each_frame_once(monkeypatch):
    """per_clip=all on a real clip: n - k pairs from one decode call that reads each needed frame
    once, and a frame that ends one pair and starts another is the same bytes in both."""
    calls: list[list[int]] = []
    real_get = DecordSource.get

    def counting_get(self, indices, size):  # the real decoder, with its calls recorded
        calls.append(list(indices))
        return real_get(self, indices, size)

    monkeypatch.setattr(DecordSource, "get", counting_get)

    def clip(path: str) -> dict:
        fields = {"clip_id": "c", "dataset": "d", "kind": "video", "instruction": "x", "class_name": "x"}
        return {**fields, "path": path, "class_id": 0}

    # Bridge MP4, 37 frames, k=5: 32 pairs; frames 5..31 are each the end of one and the start of another.
    mp4 = str(real_data("bridge", "real_videos", "bridge_real_1.mp4"))
    rows = clip_to_pairs(clip(mp4), "bridge", PairsConfig(size=32, per_clip="all"), DecodeConfig())
    assert [(r["index_t"], r["index_tk"]) for r in rows] == [(t, t + 5) for t in range(37 - 5)]
    assert [r["pair_index"] for r in rows] == list(range(32))
    assert calls == [list(range(37))]  # every frame decoded once, none twice
    for t in range(5, 32):
        assert rows[t - 5]["frame_tk"] == rows[t]["frame_t"]

    # SSv2 webm, 47 frames, k=30: 17 pairs; frames 17..29 are in no pair and are not decoded.
    calls.clear()
    webm = str(real_data("ssv2", "webm_clips", "task5", "2.webm"))
    rows = clip_to_pairs(clip(webm), "ssv2", PairsConfig(size=32, per_clip="all"), DecodeConfig())
    assert [(r["index_t"], r["index_tk"]) for r in rows] == [(t, t + 30) for t in range(47 - 30)]
    assert calls == [[*range(17), *range(30, 47)]]
