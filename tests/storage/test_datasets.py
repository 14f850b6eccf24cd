"""The Bridge raw layout and LeRobot datasets read from a bucket of the real S3 server on 127.0.0.1
(tests/storage/conftest.py), prepared as the same folders are prepared locally."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conla import storage
from conla.config import ConfigError, build
from conla.data.config import PrepareConfig
from conla.data.prepare import prepare
from tests.data.lerobot_writer import CAMERA
from tests.data.test_lerobot import SIZE, corrupt_av1, set_to_timestamp, spec, write_datasets
from tests.storage.bucket import keys, read_object, read_rows


def bridge_config(root: str, out: str) -> PrepareConfig:
    return build(
        PrepareConfig,
        {
            "dataset": {"format": "bridge", "root": root},
            "pairs": {"size": 32, "per_clip": 2},
            "decode": {"workers": 2, "clips_per_task": 2},
            "output": {"dir": out},
            "tracking": {"enabled": False},
        },
    )


def test_the_bridge_layout_in_a_bucket_prepares_to_the_rows_and_rejects_of_the_local_folder(
    ray_cluster, sample_dir, bucket, s3_client, tmp_path
):
    """The Bridge sample with more bad trajectories beside its own (one without policy_out.pkl): no
    lang.txt, a frame missing, a frame that is not a JPEG, a lang.txt that is not UTF-8. Prepared
    from a local folder and from the bucket, the pairs (frames, actions, labels) and the reject
    reasons are the same, the paths aside."""
    local = tmp_path / "bridge"
    shutil.copytree(sample_dir / "bridge", local)
    corrupt = json.loads((local / "corrupt.json").read_text())
    trajs = sorted(
        p.parent for p in local.rglob("lang.txt") if p.parent.relative_to(local).as_posix() not in corrupt
    )
    (trajs[0] / "lang.txt").unlink()
    (trajs[1] / "images0" / "im_3.jpg").unlink()
    (trajs[2] / "images0" / "im_0.jpg").write_bytes(b"not a jpeg")
    (trajs[3] / "lang.txt").write_bytes(b"\xff\xfe move left")
    storage.upload_dir(local, f"{bucket}/bridge")

    here = prepare(bridge_config(str(local), str(tmp_path / "out")))
    there = prepare(bridge_config(f"{bucket}/bridge", f"{bucket}/prepared"))
    assert there.output_dir == f"{bucket}/prepared"

    def comparable(rows: list[dict], root: str) -> list[dict]:
        for r in rows:
            assert r["source"].startswith(root + "/") and r["motion_path"].startswith(root + "/")
        return sorted(
            ({k: v for k, v in r.items() if k not in ("source", "motion_path")} for r in rows),
            key=lambda r: (r["clip_id"], r["pair_index"]),
        )

    local_rows = pq.read_table(here.output_dir / "pairs").to_pylist()
    bucket_rows = read_rows(s3_client, bucket, "prepared/pairs")
    assert len({r["clip_id"] for r in local_rows}) == len(trajs) - 4
    assert comparable(bucket_rows, f"{bucket}/bridge") == comparable(local_rows, str(local))

    local_rejects = pq.read_table(here.output_dir / "rejects.parquet").to_pylist()
    bucket_rejects = pq.read_table(
        io.BytesIO(read_object(s3_client, f"{bucket}/prepared/rejects.parquet"))
    ).to_pylist()
    reasons = {r["clip_id"]: r["reason"].replace(str(local), "ROOT") for r in local_rejects}
    assert {r["clip_id"]: r["reason"].replace(f"{bucket}/bridge", "ROOT") for r in bucket_rejects} == reasons
    assert {r["path"].replace(str(local), "ROOT") for r in local_rejects} == {
        r["path"].replace(f"{bucket}/bridge", "ROOT") for r in bucket_rejects
    }
    bad = [t.relative_to(local).as_posix() for t in trajs[:4]]
    assert reasons[bad[0]] == "lang.txt not found (no instruction)"
    assert reasons[bad[1]].startswith("frames missing in ROOT/") and "im_3.jpg" in reasons[bad[1]]
    assert reasons[bad[2]] == "im_0.jpg is not a readable image"
    assert reasons[bad[3]].startswith("lang.txt is not valid UTF-8")
    assert all("policy_out.pkl not found" in reasons[c] for c in corrupt)
    assert len(reasons) == 4 + len(corrupt)
    summary = json.loads(read_object(s3_client, f"{bucket}/prepared/summary.json"))
    assert (summary["clips_kept"], summary["clips_rejected"]) == (len(trajs) - 4, 4 + len(corrupt))
    assert "prepared/classes.json" in keys(s3_client, bucket, "prepared")


@pytest.fixture(scope="module")
def lerobot_datasets(tmp_path_factory) -> dict[str, Path]:
    """Two datasets written by lerobot's own writer (tests/data/lerobot_writer.py): "shared", three
    episodes of 12, 15 and 10 frames in one video file; "each", five episodes of 10 frames, each in
    a video file of its own."""
    base = tmp_path_factory.mktemp("lerobot")
    return write_datasets(
        base, [spec(base / "shared", [12, 15, 10]), spec(base / "each", [10] * 5, video_file_mb=1e-6)]
    )


def test_a_lerobot_dataset_in_a_bucket_reads_and_prepares_as_its_local_folder(
    ray_cluster, lerobot_datasets, bucket, s3_client, tmp_path
):
    """The episode tables, data tables and info.json read through the bucket's filesystem give the
    clips the local folder gives (three episodes of one shared video); with a missing video, an
    undecodable one and an episode past its video's end, prepare from the bucket keeps and rejects
    what the local prepare does, with the same reasons."""
    from conla.data.readers.lerobot import LeRobotReader

    shared = lerobot_datasets["shared"]
    storage.upload_dir(shared, f"{bucket}/shared")
    here = [r.to_row() for r in LeRobotReader(shared).read()]
    there = [r.to_row() for r in LeRobotReader(f"{bucket}/shared").read()]
    assert len(here) == 3 and all(r["path"].startswith(f"{bucket}/shared/videos/") for r in there)
    assert [{**r, "path": None} for r in there] == [{**r, "path": None} for r in here]

    local = tmp_path / "each"
    shutil.copytree(lerobot_datasets["each"], local)
    videos = sorted((local / "videos" / CAMERA).glob("chunk-*/file-*.mp4"))
    videos[2].unlink()
    corrupt_av1(videos[3])
    set_to_timestamp(local, 4, 2.5)  # its video holds 1.0 s
    storage.upload_dir(local, f"{bucket}/each")

    def lerobot_config(root: str, out: str) -> PrepareConfig:
        return build(
            PrepareConfig,
            {
                "dataset": {"format": "lerobot", "root": root},
                "pairs": {"size": SIZE, "per_clip": "all"},
                "decode": {"workers": 2, "clips_per_task": 1},
                "labeling": {"min_class_count": 1},
                "output": {"dir": out},
                "tracking": {"enabled": False},
            },
        )

    done_here = prepare(lerobot_config(str(local), str(tmp_path / "out")))
    prepare(lerobot_config(f"{bucket}/each", f"{bucket}/prepared"))
    local_rows = pq.read_table(done_here.output_dir / "pairs").to_pylist()
    bucket_rows = read_rows(s3_client, bucket, "prepared/pairs")
    assert {r["clip_id"] for r in bucket_rows} == {"episode_000000", "episode_000001"}
    assert all(r["source"].startswith(f"{bucket}/each/videos/") for r in bucket_rows)

    def comparable(rows):
        return sorted(({**r, "source": None} for r in rows), key=lambda r: (r["clip_id"], r["pair_index"]))

    assert comparable(bucket_rows) == comparable(local_rows)
    local_rejects = pq.read_table(done_here.output_dir / "rejects.parquet").to_pylist()
    bucket_rejects = pq.read_table(
        io.BytesIO(read_object(s3_client, f"{bucket}/prepared/rejects.parquet"))
    ).to_pylist()

    def reasons(rows, root: str) -> dict:
        return {
            r["clip_id"]: (r["stage"], r["path"].replace(root, "ROOT"), r["reason"].replace(root, "ROOT"))
            for r in rows
        }

    expected = reasons(local_rejects, str(local))
    assert reasons(bucket_rejects, f"{bucket}/each") == expected
    assert set(expected) == {"episode_000002", "episode_000003", "episode_000004"}
    assert expected["episode_000002"][0::2] == ("read", "video file not found")
    assert expected["episode_000003"][2].endswith(
        "OpenCV cannot open the file (not a video, or an unsupported codec)"
    )
    assert "conla-spill" not in expected["episode_000003"][2]
    assert (
        expected["episode_000004"][2]
        == "segment 0.0-2.5 s ends after the video's 1.0 s (10 frames at 10 fps)"
    )


@pytest.mark.parametrize("layout", ["bridge", "lerobot"])
def test_a_bridge_or_lerobot_root_missing_from_the_bucket_fails_before_work(layout, bucket, tmp_path):
    cfg = bridge_config(f"{bucket}/none", str(tmp_path / "out"))
    cfg.dataset.format = layout
    with pytest.raises(ConfigError, match=rf"^dataset\.root: '{bucket}/none' does not exist"):
        prepare(cfg)
    assert not (tmp_path / "out").exists()
