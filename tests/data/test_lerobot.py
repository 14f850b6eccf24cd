"""dataset.format=lerobot on datasets written in the test by the lerobot package's own writer
(v3.0 layout, AV1 videos; tests/data/lerobot_writer.py in .venv-lerobot), prepared on the shared Ray
cluster: episodes at their timestamps, their tasks and 7-D actions, and the bad episodes rejected."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conla.config import build
from conla.data.config import PrepareConfig
from conla.data.frames import decode_frame
from conla.data.prepare import prepare
from conla.data.readers.lerobot import LeRobotReader
from conla.data.readers.ssv2 import DatasetError
from conla.data.video import OpenCVSource, open_source
from tests.conftest import REPO
from tests.data.lerobot_writer import CAMERA, frame_action, frame_image

WRITER_PY = REPO / ".venv-lerobot" / "bin" / "python"
FPS, SIZE = 10, 32
TASKS = ("push the red block to the left", "move the cup to the right", "put the spoon on the towel")


def spec(root: Path, lengths: list[int], **extra) -> dict:
    episodes = [{"task": TASKS[e % len(TASKS)], "frames": n} for e, n in enumerate(lengths)]
    return {"root": str(root), "fps": FPS, "size": SIZE, "episodes": episodes, **extra}


def write_datasets(base: Path, specs: list[dict]) -> dict[str, Path]:
    """Run lerobot's own writer (in its venv) on ``specs``; each dataset's folder by its name."""
    if not WRITER_PY.is_file():
        pytest.fail(f"{WRITER_PY} not found: `make lerobot-writer` installs lerobot's writer")
    (base / "specs.json").write_text(json.dumps(specs))
    done = subprocess.run(
        [str(WRITER_PY), str(REPO / "tests" / "data" / "lerobot_writer.py"), str(base / "specs.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if done.returncode:
        sys.stderr.write(done.stderr[-4000:])
        pytest.fail(f"lerobot's writer failed (exit {done.returncode})")
    return {Path(s["root"]).name: Path(s["root"]) for s in specs}


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, Path]:
    """Three datasets, written in one run of lerobot's writer: "shared", three episodes of 12, 15 and
    10 frames one after another in one video file; "each", five episodes of 10 frames, each in a
    video file of its own (video files of at most ~1 byte); "six", one episode of a 6-D robot (an
    SO-100 arm's action)."""
    base = tmp_path_factory.mktemp("lerobot")
    return write_datasets(
        base,
        [
            spec(base / "shared", [12, 15, 10]),
            spec(base / "each", [10] * 5, video_file_mb=1e-6),
            spec(base / "six", [8], action_dims=6),
        ],
    )


@pytest.fixture(scope="module")
def shared_file(written) -> Path:
    return written["shared"]


@pytest.fixture(scope="module")
def one_file_each(written) -> Path:
    return written["each"]


def config(root: Path, tmp_path: Path, tracking_uri: str, **dataset) -> PrepareConfig:
    return build(
        PrepareConfig,
        {
            "dataset": {"format": "lerobot", "root": str(root), **dataset},
            "pairs": {"size": SIZE, "per_clip": "all"},
            "decode": {"workers": 2, "clips_per_task": 1},
            "labeling": {"min_class_count": 1},
            "output": {"dir": str(tmp_path / "out")},
            "tracking": {"uri": tracking_uri, "experiment": "tests"},
        },
    )


def nearest_frame(frame: np.ndarray, lengths: list[int]) -> tuple[int, int]:
    """The (episode, frame index) whose written image is nearest to a decoded frame."""
    candidates = [(e, i) for e, n in enumerate(lengths) for i in range(n)]
    errors = [np.abs(frame.astype(int) - frame_image(e, i, SIZE)).mean() for e, i in candidates]
    return candidates[int(np.argmin(errors))]


def test_decord_cannot_read_lerobots_av1_and_opencv_does(shared_file):
    """The AV1 video decord refuses ("cannot find video stream") is read through the OpenCV fallback,
    each frame at its index."""
    video = next((shared_file / "videos" / CAMERA).glob("chunk-*/file-*.mp4"))
    info = json.loads((shared_file / "meta" / "info.json").read_text())
    assert info["features"][CAMERA]["info"]["video.codec"] == "av1"
    with pytest.raises(Exception, match="cannot"):
        open_source(str(video), backend="decord", fallback=False)
    source = open_source(str(video), size=SIZE)
    assert isinstance(source, OpenCVSource) and source.num_frames == 37 and source.fps == FPS
    frames = source.get([0, 11, 12, 30], SIZE)
    assert [nearest_frame(f, [12, 15, 10]) for f in frames] == [(0, 0), (0, 11), (1, 0), (2, 3)]


def test_episodes_become_pairs_at_their_timestamps(ray_cluster, shared_file, tmp_path, tracking_uri):
    lengths, k = [12, 15, 10], 5
    result = prepare(config(shared_file, tmp_path, tracking_uri))
    pairs = pq.read_table(result.output_dir / "pairs").to_pylist()
    assert pq.read_table(result.output_dir / "rejects.parquet").num_rows == 0
    firsts = {f"episode_{e:06d}": sum(lengths[:e]) for e in range(3)}
    assert {r["clip_id"] for r in pairs} == set(firsts)
    for e, n in enumerate(lengths):  # per_clip=all: n - k pairs, none across an episode's end
        rows = [r for r in pairs if r["clip_id"] == f"episode_{e:06d}"]
        assert len(rows) == n - k
        assert {r["instruction"] for r in rows} == {TASKS[e]}
    for r in pairs:
        e, first = int(r["clip_id"][-6:]), firsts[r["clip_id"]]
        assert r["interval"] == k and r["dataset"] == "lerobot" and r["source"].endswith(".mp4")
        for column, index in (("frame_t", r["index_t"]), ("frame_tk", r["index_tk"])):
            frame = decode_frame(r[column], r["encoding"], r["height"], r["width"])
            assert nearest_frame(frame, lengths) == (e, index - first), (r["clip_id"], column, index)
        np.testing.assert_allclose(r["action"], frame_action(e, r["index_t"] - first), rtol=1e-6)
    classes = json.loads((result.output_dir / "classes.json").read_text())
    assert classes["source"] == "spacy_verb_direction"
    assert all(r["class_name"] and r["class_id"] is not None for r in pairs)
    assert len({r["class_name"] for r in pairs}) == 3  # three instructions, three (verb, direction) classes

    from conla.train.policy_data import load_rows  # what stage 3 trains on: frame, instruction, 7-D action

    rows = load_rows(result.output_dir / "pairs", None, set(), "action", limit=1000)
    assert rows["target"].shape == (len(pairs), 7) and rows["frame"].shape == (len(pairs), SIZE, SIZE, 3)
    assert np.isfinite(rows["target"]).all()


def corrupt_av1(video: Path) -> None:
    """Scramble the coded frames, keeping the MP4 header that says it holds AV1."""
    data = bytearray(video.read_bytes())
    start = data.find(b"mdat") + 4
    for i in range(start + 16, len(data), 3):
        data[i] ^= 0x5A
    video.write_bytes(bytes(data))


def set_to_timestamp(root: Path, episode: int, seconds: float) -> None:
    path = next((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    table = pq.read_table(path)
    column = f"videos/{CAMERA}/to_timestamp"
    values = table[column].to_pylist()
    values[episode] = seconds
    index = table.schema.get_field_index(column)
    pq.write_table(table.set_column(index, column, pa.array(values, table.schema.field(column).type)), path)


def test_bad_episodes_are_rejected_and_the_others_kept(ray_cluster, one_file_each, tmp_path, tracking_uri):

    root = tmp_path / "dataset"
    shutil.copytree(one_file_each, root)
    videos = sorted((root / "videos" / CAMERA).glob("chunk-*/file-*.mp4"))
    assert len(videos) == 5  # one video file per episode
    videos[2].unlink()
    corrupt_av1(videos[3])
    set_to_timestamp(root, 4, 2.5)  # its video holds 1.0 s

    result = prepare(config(root, tmp_path, tracking_uri))
    pairs = pq.read_table(result.output_dir / "pairs").to_pylist()
    assert {r["clip_id"] for r in pairs} == {"episode_000000", "episode_000001"}
    assert len(pairs) == 2 * (10 - 5)
    rejects = {r["clip_id"]: r for r in pq.read_table(result.output_dir / "rejects.parquet").to_pylist()}
    print(json.dumps(rejects, indent=1))
    assert set(rejects) == {"episode_000002", "episode_000003", "episode_000004"}
    missing, broken, past = (rejects[f"episode_00000{e}"] for e in (2, 3, 4))
    assert (missing["stage"], missing["reason"], missing["path"]) == (
        "read",
        "video file not found",
        str(videos[2]),
    )
    assert broken["stage"] == "decode" and broken["path"] == str(videos[3])
    assert broken["reason"].endswith(
        "OpenCV fallback: OpenCV cannot open the file (not a video, or an unsupported codec)"
    )
    assert past["stage"] == "decode"
    assert past["reason"] == "segment 0.0-2.5 s ends after the video's 1.0 s (10 frames at 10 fps)"
    summary = json.loads((result.output_dir / "summary.json").read_text())
    assert (summary["clips_seen"], summary["clips_kept"], summary["clips_rejected"]) == (5, 2, 3)


def test_camera_and_layout_errors_name_the_file(shared_file, tmp_path):
    with pytest.raises(
        DatasetError, match=r"dataset.camera='wrist' is not one of its cameras \(observation.images.front\)"
    ):
        list(LeRobotReader(shared_file, camera="wrist").read())
    assert len(list(LeRobotReader(shared_file, camera="front").read())) == 3  # the short name works
    old = tmp_path / "old"
    (old / "meta").mkdir(parents=True)
    (old / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10}))
    with pytest.raises(DatasetError, match="codebase_version 'v2.1'.*convert_dataset_v21_to_v30"):
        list(LeRobotReader(old).read())
    with pytest.raises(DatasetError, match="LeRobot dataset folder not found"):
        list(LeRobotReader(tmp_path / "nope").read())


@pytest.mark.parametrize("damage", ["zeroed", "truncated"])
def test_a_zeroed_or_truncated_av1_stream_is_a_decode_error_naming_both_decoders(
    one_file_each, tmp_path, damage
):
    """The coded frames zeroed (the MP4 header intact) or the file cut half-way through them."""
    from conla.data.config import DecodeConfig, PairsConfig
    from conla.data.pairs import clip_to_pairs
    from conla.data.video import DecodeError

    root = tmp_path / "dataset"
    shutil.copytree(one_file_each, root)
    clip = next(iter(LeRobotReader(root).read()))
    data = bytearray(Path(clip.path).read_bytes())
    start = data.find(b"mdat") + 4
    if damage == "zeroed":
        data[start + 4 :] = bytes(len(data) - start - 4)
    else:
        del data[start + (len(data) - start) // 2 :]
    Path(clip.path).write_bytes(bytes(data))
    with pytest.raises(
        DecodeError, match=r"^decord cannot open the file: .*; OpenCV fallback: OpenCV cannot open"
    ):
        clip_to_pairs(clip.to_row(), "lerobot", PairsConfig(size=SIZE, per_clip="all"), DecodeConfig())


def test_the_config_checks_the_lerobot_keys_before_any_work(tmp_path):
    from conla.config import ConfigError
    from conla.data.config import DatasetConfig

    cfg = build(DatasetConfig, {"format": "lerobot", "root": "r", "camera": "front"})
    assert (
        cfg.camera,
        build(PrepareConfig, {"dataset": {"format": "lerobot", "root": "r"}}).pairs.interval_for("lerobot"),
    ) == ("front", 5)
    with pytest.raises(ConfigError, match="root: required for format 'lerobot'"):
        build(DatasetConfig, {"format": "lerobot"})
    with pytest.raises(
        ConfigError, match="camera: picks a camera of a bridge or lerobot dataset; format 'ssv2'"
    ):
        build(
            DatasetConfig,
            {"format": "ssv2", "root": "r", "labels": "l", "annotations": "a", "camera": "front"},
        )
    cfg = build(DatasetConfig, {"format": "lerobot", "root": str(tmp_path / "nope")})
    with pytest.raises(ValueError, match=r"dataset.root: '.*nope' does not exist"):
        cfg.check_paths()


def test_an_episodes_data_rows_must_match_its_video(one_file_each, tmp_path):
    """Actions come from the data files: an episode without rows there, or with fewer frames in its
    video segment than rows, is rejected naming the file; a missing data file rejects its episodes."""
    from conla.data.config import DecodeConfig, PairsConfig
    from conla.data.pairs import SegmentError, clip_to_pairs

    root = tmp_path / "dataset"
    shutil.copytree(one_file_each, root)
    data = next((root / "data").glob("chunk-*/file-*.parquet"))
    table = pq.read_table(data)
    pq.write_table(table.filter(pa.compute.not_equal(table["episode_index"], 1)), data)
    set_to_timestamp(root, 3, 0.5)  # 5 frames of its video for its 10 rows
    set_to_timestamp(root, 0, 0.0)  # ends where it starts
    records = {r.clip_id: r for r in LeRobotReader(root).read()}
    assert records["episode_000001"].reason == "no frames of episode 1 in its data file"
    assert records["episode_000001"].path == str(data)
    assert records["episode_000000"].reason == (
        f"episode row's {CAMERA} timestamps are not 0 <= from < to (0.0, 0.0)"
    )
    clip = records["episode_000003"]
    with pytest.raises(
        SegmentError, match="the episode has 10 frames in its data but its video segment holds 5"
    ):
        clip_to_pairs(clip.to_row(), "lerobot", PairsConfig(size=SIZE, per_clip="all"), DecodeConfig())

    set_to_timestamp(root, 0, 1.0)
    data.unlink()
    rejects = list(LeRobotReader(root).read())
    assert {(r.stage, r.reason, r.path) for r in rejects} == {("read", "data file not found", str(data))}
    assert len(rejects) == 5


def test_an_action_that_is_not_7d_is_left_out_and_the_pairs_kept(written):
    from conla.data.config import DecodeConfig, PairsConfig
    from conla.data.pairs import clip_to_pairs

    (clip,) = LeRobotReader(written["six"]).read()
    assert clip.instruction == TASKS[0] and clip.frame_actions is None
    rows = clip_to_pairs(clip.to_row(), "lerobot", PairsConfig(size=SIZE, per_clip="all"), DecodeConfig())
    assert len(rows) == 8 - 5 and all(r["action"] is None for r in rows)
