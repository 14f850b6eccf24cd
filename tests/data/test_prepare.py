"""The Ray Data prepare job on a real local Ray cluster: outputs, rejects, labels, subsets, MLflow."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conla.config import ConfigError, UserError, build
from conla.data.config import PrepareConfig
from conla.data.frames import decode_frame
from conla.data.prepare import PrepareError, class_source, in_fraction, prepare
from conla.data.sample import dataset_section
from tests.conftest import real_data


def make_config(tmp_path, tracking_uri, **dataset) -> PrepareConfig:
    return build(
        PrepareConfig,
        {
            "dataset": dataset,
            "pairs": {"size": 32, "per_clip": 2},
            "decode": {"workers": 2, "clips_per_task": 2},
            "labeling": {"min_class_count": 1},
            "output": {"dir": str(tmp_path / "out")},
            "tracking": {"uri": tracking_uri, "experiment": "tests"},
        },
    )


def ssv2_config(root, tmp_path, tracking_uri) -> PrepareConfig:
    return make_config(tmp_path, tracking_uri, **dataset_section(root.parent, "ssv2"))


def test_ssv2_sample_keeps_every_good_clip_and_rejects_the_bad(
    ray_cluster, sample_dir, tmp_path, tracking_uri
):
    root = sample_dir / "ssv2"
    result = prepare(ssv2_config(root, tmp_path, tracking_uri))
    out = result.output_dir
    corrupt = json.loads((root / "corrupt.json").read_text())
    good = {e["id"] for e in json.loads((root / "train.json").read_text())} - set(corrupt)

    pairs = pq.read_table(out / "pairs").to_pylist()
    assert {r["clip_id"] for r in pairs} == good  # no good clip lost
    assert len(pairs) == 2 * len(good)
    rejects = pq.read_table(out / "rejects.parquet").to_pylist()
    assert {r["clip_id"] for r in rejects} == set(corrupt)  # exactly the bad ones, once each
    assert len(rejects) == len(corrupt)
    reasons = {corrupt[r["clip_id"]]: r["reason"] for r in rejects}
    print(json.dumps(reasons, indent=1))
    assert any("0 bytes" in v for v in reasons.values())
    assert any("needs at least 31 for frame interval 30" in v for v in reasons.values())
    assert any("video file not found" in v for v in reasons.values())

    row = pairs[0]
    assert row["index_tk"] - row["index_t"] == row["interval"] == 30
    frame = decode_frame(row["frame_t"], row["encoding"], row["height"], row["width"])
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    assert row["motion_path"] and json.loads(Path(row["motion_path"]).read_text())

    classes = json.loads((out / "classes.json").read_text())
    labels = json.loads((root / "labels.json").read_text())
    assert classes["num_classes"] == len(labels) and classes["source"] == "ssv2_templates"
    for r in pairs:
        assert labels[classes["classes"][r["class_id"]]["name"]] == str(r["class_id"])
    assert sum(c["pairs"] for c in classes["classes"]) == len(pairs)

    summary = json.loads((out / "summary.json").read_text())
    assert summary["clips_seen"] == len(good) + len(corrupt)
    assert (summary["clips_kept"], summary["clips_rejected"], summary["pairs_written"]) == (
        len(good),
        len(corrupt),
        len(pairs),
    )
    assert (out / "config.yaml").is_file() and (out / "class_histogram.png").read_bytes()[:4] == b"\x89PNG"

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri)
    run = client.get_run(result.run.split()[2])
    assert run.data.metrics["pairs_written"] == len(pairs)
    assert run.data.params["pairs.size"] == "32"
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {
        "config.yaml",
        "classes.json",
        "summary.json",
        "rejects.parquet",
        "class_histogram.png",
    } <= artifacts

    # Same job again: same MLflow run (found by name), outputs replaced, not appended.
    again = prepare(ssv2_config(root, tmp_path, tracking_uri))
    assert again.run.split()[2] == run.info.run_id
    assert pq.read_table(out / "pairs").num_rows == len(pairs)


def test_bridge_sample_labels_with_spacy_and_keeps_actions(ray_cluster, sample_dir, tmp_path, tracking_uri):
    cfg = make_config(tmp_path, tracking_uri, format="bridge", root=str(sample_dir / "bridge"))
    result = prepare(cfg)
    out = result.output_dir
    pairs = pq.read_table(out / "pairs").to_pylist()
    corrupt = json.loads((sample_dir / "bridge" / "corrupt.json").read_text())
    rejects = pq.read_table(out / "rejects.parquet").to_pylist()
    assert {r["clip_id"] for r in rejects} == set(corrupt)
    assert all("policy_out.pkl" in r["reason"] for r in rejects)
    assert len({r["clip_id"] for r in pairs}) == 12
    assert all(len(r["action"]) == 7 and r["interval"] == 5 for r in pairs)
    classes = json.loads((out / "classes.json").read_text())
    assert classes["source"] == "spacy_verb_direction"
    names = {c["name"] for c in classes["classes"]}
    assert all("/" in n or n == "uncertain" for n in names)
    # Where the instruction names a direction, the spaCy label's direction is the recorded motion's.
    with_direction = 0
    for r in pairs:
        direction = json.loads(Path(r["motion_path"]).read_text())["direction"]
        if r["class_name"] != "uncertain" and not r["class_name"].endswith("/none"):
            assert r["class_name"].split("/")[1] in DIRECTION_WORDS[direction], (
                r["instruction"],
                r["class_name"],
            )
            with_direction += 1
    assert with_direction >= len(pairs) // 3
    outcomes = pq.read_table(out / "labels.parquet").to_pylist()
    assert sum(o["clips"] for o in outcomes) == 12 + len(corrupt) - len(
        [r for r in rejects if r["stage"] == "read"]
    )


DIRECTION_WORDS = {
    "left": {"left"},
    "right": {"right"},
    "up": {"up", "upward"},
    "down": {"down", "downward"},
    "toward": {"toward", "backward", "closer", "back"},
    "away": {"away", "forward"},
}


def test_opencv_backend_keeps_the_same_clips(ray_cluster, sample_dir, tmp_path, tracking_uri):
    cfg = ssv2_config(sample_dir / "ssv2", tmp_path, tracking_uri)
    cfg.decode.backend = "opencv"
    result = prepare(cfg)
    corrupt = json.loads((sample_dir / "ssv2" / "corrupt.json").read_text())
    assert result.summary["clips_kept"] == 12 and result.summary["clips_rejected"] == len(corrupt)


@pytest.mark.parametrize(("layout", "interval"), [("ssv2", 30), ("bridge", 5)])
def test_per_clip_all_writes_every_valid_start(
    ray_cluster, sample_dir, tmp_path, tracking_uri, layout, interval
):
    """pairs.per_clip=all: each kept clip of n frames gives exactly n - k pairs, starts 0 .. n-k-1."""
    cfg = make_config(tmp_path, tracking_uri, **dataset_section(sample_dir, layout))
    cfg.pairs.per_clip = "all"
    result = prepare(cfg)
    rows = pq.read_table(result.output_dir / "pairs").to_pylist()
    by_clip: dict[str, list[dict]] = {}
    for row in rows:
        by_clip.setdefault(row["clip_id"], []).append(row)
    assert len(by_clip) == result.summary["clips_kept"] > 0
    for clip_rows in by_clip.values():
        n = clip_rows[0]["num_frames"]
        assert n > interval and all(r["interval"] == interval for r in clip_rows)
        assert sorted(r["index_t"] for r in clip_rows) == list(range(n - interval))
        assert all(r["index_tk"] == r["index_t"] + interval for r in clip_rows)
    # The sample's clips: SSv2 48 frames (18 pairs at k=30), Bridge 24 frames (19 pairs at k=5).
    frames = 48 if layout == "ssv2" else 24
    assert {len(v) for v in by_clip.values()} == {frames - interval}
    assert result.summary["pairs_written"] == len(rows)
    assert (result.output_dir / "config.yaml").read_text().count("per_clip: all") == 1


def test_fraction_subsets_are_nested():
    ids = [str(i) for i in range(20000)]
    tenth = {i for i in ids if in_fraction(i, 0.1)}
    half = {i for i in ids if in_fraction(i, 0.5)}
    assert tenth <= half
    assert abs(len(tenth) / len(ids) - 0.1) < 0.01 and abs(len(half) / len(ids) - 0.5) < 0.02
    assert tenth != {i for i in ids if in_fraction(i, 0.1, seed=1)}  # a different seed, a different subset


def test_fraction_in_the_job(ray_cluster, sample_dir, tmp_path, tracking_uri):
    cfg = ssv2_config(sample_dir / "ssv2", tmp_path, tracking_uri)
    cfg.dataset.fraction = 0.5
    result = prepare(cfg)
    kept = set(pq.read_table(result.output_dir / "pairs", columns=["clip_id"]).column("clip_id").to_pylist())
    assert kept and all(in_fraction(c, 0.5) for c in kept)
    assert result.summary["fraction"] == 0.5


def test_real_ssv2_clips_with_corrupt_neighbours(ray_cluster, tmp_path, tracking_uri):
    """The 9 real clips in an SSv2 layout, next to a zero-byte, a truncated, a non-video and a
    missing file and an entry whose template the labels JSON lacks: every real clip is kept."""
    clips = real_data("ssv2", "webm_clips")
    labels = real_data("ssv2", "annotations", "something-something-v2-labels.json")
    videos = tmp_path / "videos"
    videos.mkdir()
    templates = {
        "5": "Closing [something]",
        "41": "Moving [something] away from the camera",
        "93": "Pushing [something] from left to right",
    }
    entries = []
    for task, template in templates.items():
        for n in range(3):
            clip_id = f"{task}{n}"
            shutil.copy(clips / f"task{task}" / f"{n}.webm", videos / f"{clip_id}.webm")
            entries.append(
                {
                    "id": clip_id,
                    "label": template.replace("[something]", "a box").lower(),
                    "template": template,
                    "placeholders": ["a box"],
                }
            )
    (videos / "900.webm").write_bytes(b"")
    (videos / "901.webm").write_bytes((clips / "task5" / "0.webm").read_bytes()[:3000])
    (videos / "902.webm").write_text("not a video\n" * 100)
    (videos / "904.webm").write_bytes((clips / "task5" / "1.webm").read_bytes())
    bad = {
        "900": "Closing [something]",
        "901": "Closing [something]",
        "902": "Closing [something]",
        "903": "Closing [something]",
        "904": "Juggling [something]",
    }
    entries += [{"id": i, "label": "x", "template": t, "placeholders": ["x"]} for i, t in bad.items()]
    annotations = tmp_path / "val.json"
    annotations.write_text(json.dumps(entries))

    cfg = make_config(
        tmp_path,
        tracking_uri,
        format="ssv2",
        root=str(videos),
        labels=str(labels),
        annotations=str(annotations),
    )
    cfg.pairs.size = 64
    result = prepare(cfg)
    pairs = pq.read_table(result.output_dir / "pairs", columns=["clip_id", "class_id"]).to_pylist()
    assert {r["clip_id"] for r in pairs} == {f"{t}{n}" for t in templates for n in range(3)}
    assert {r["class_id"] for r in pairs} == {5, 41, 93}
    rejects = {r["clip_id"]: r for r in pq.read_table(result.output_dir / "rejects.parquet").to_pylist()}
    assert set(rejects) == set(bad)
    assert "0 bytes" in rejects["900"]["reason"]
    assert rejects["903"]["reason"] == "video file not found"
    assert "not in the labels JSON" in rejects["904"]["reason"]
    assert rejects["901"]["stage"] == rejects["902"]["stage"] == "decode"
    assert result.summary["num_classes"] == 174


def test_manifest_with_free_text(ray_cluster, tmp_path, tracking_uri):
    clips = real_data("ssv2", "webm_clips")
    manifest = tmp_path / "clips.jsonl"
    rows = [
        {"path": str(clips / "task93" / "0.webm"), "instruction": "Push the box from left to right."},
        {"path": str(clips / "task5" / "0.webm"), "instruction": "close the box"},
        {"path": str(clips / "task5" / "1.webm"), "instruction": "关上盒子"},
        {"path": str(clips / "task41" / "1.webm"), "instruction": "pick up the box and put it down"},
        {"path": str(clips / "task41" / "2.webm"), "instruction": ""},
    ]
    manifest.write_text("\n".join(json.dumps(r, ensure_ascii=False) for r in rows))
    result = prepare(make_config(tmp_path, tracking_uri, format="manifest", manifest=str(manifest)))
    pairs = pq.read_table(result.output_dir / "pairs", columns=["clip_id", "class_name"]).to_pylist()
    assert {(r["clip_id"].split("/")[-2], r["class_name"]) for r in pairs} == {
        ("task93", "push/right"),
        ("task5", "close/none"),
    }
    rejects = pq.read_table(result.output_dir / "rejects.parquet").to_pylist()
    assert sorted(r["stage"] for r in rejects) == ["label", "label", "label"]
    reasons = " | ".join(r["reason"] for r in rejects)
    assert (
        "conjunction" in reasons and "empty after normalization" in reasons and "empty instruction" in reasons
    )


def test_class_source_names_who_gave_the_classes():
    # A manifest whose rows all carry a label is not labeled by spaCy: classes.json must not say so.
    assert class_source("manifest", ssv2_vocabulary=False, spacy_labeled=False) == "manifest_labels"
    assert class_source("manifest", ssv2_vocabulary=False, spacy_labeled=True) == "spacy_verb_direction"
    assert class_source("bridge", ssv2_vocabulary=False, spacy_labeled=True) == "spacy_verb_direction"
    assert class_source("ssv2", ssv2_vocabulary=True, spacy_labeled=False) == "ssv2_templates"


def test_everything_rejected_is_an_error_with_outputs_written(ray_cluster, tmp_path, tracking_uri):
    videos = tmp_path / "v"
    videos.mkdir()
    (videos / "1.webm").write_bytes(b"")
    labels, ann = tmp_path / "l.json", tmp_path / "a.json"
    labels.write_text(json.dumps({"Closing something": "0"}))
    ann.write_text(
        json.dumps(
            [{"id": "1", "label": "closing x", "template": "Closing [something]", "placeholders": ["x"]}]
        )
    )
    cfg = make_config(
        tmp_path, tracking_uri, format="ssv2", root=str(videos), labels=str(labels), annotations=str(ann)
    )
    with pytest.raises(PrepareError, match="all 1 inputs were rejected"):
        prepare(cfg)
    assert pq.read_table(tmp_path / "out" / "rejects.parquet").num_rows == 1


def test_missing_paths_fail_before_work(tmp_path, tracking_uri):
    cfg = make_config(tmp_path, tracking_uri, format="bridge", root=str(tmp_path / "nope"))
    with pytest.raises(ConfigError, match="dataset.root: .* does not exist"):
        prepare(cfg)
    assert not (tmp_path / "out").exists()


def write_counting_video(path: Path, frames: int = 64, fps: int = 8) -> None:
    """Frame i is uniformly grey at level 4 i, so a decoded frame tells which frame it is (MPEG-4
    Part 2: OpenCV's own encoder, which still writes once decord is loaded)."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (64, 48))
    assert writer.isOpened()
    for i in range(frames):
        writer.write(np.full((48, 64, 3), 4 * i, np.uint8))
    writer.release()


def frame_number(row: dict, column: str) -> float:
    pixels = decode_frame(row[column], row["encoding"], row["height"], row["width"])
    return (float(pixels.mean()) + 2.7) / 4  # the codec darkens a flat frame by about 2.7 levels


SEGMENTS = {  # unit: (rows of the manifest, the frames [first, stop) of the three good segments)
    "seconds": (["0,2", "2,5", "5,"], [(0, 16), (16, 40), (40, 64)]),
    "frames": (["0,16", "16,40", "40,64"], [(0, 16), (16, 40), (40, 64)]),
}
PAST_END = {
    "seconds": ("6,9", "segment 6.0-9.0 s ends after the video's 8.0 s (64 frames at 8 fps)"),
    "frames": ("50,70", "segment 50-70 frames ends after the video's 64 frames"),
}


@pytest.mark.parametrize(("unit", "backend"), [("seconds", "decord"), ("frames", "opencv")])
def test_segments_of_one_long_video(ray_cluster, tmp_path, tracking_uri, unit, backend):
    """One 8 s video (64 frames at 8 fps), three segments: three clips whose pairs lie inside their
    segment (their frames' pixels say so too); a segment past the end and a bad row are rejects with
    their reasons, the rest are kept; each row's action reaches its pairs. The seconds manifest uses
    its own column names, mapped with dataset.columns."""
    write_counting_video(tmp_path / "long.mp4")
    rows, frames = SEGMENTS[unit]
    actions = [[0.1 * s, 0, 0, 0, 0, 0, 1] for s in range(3)]
    lines = [f'long.mp4,push the box,push/left,{seg},"{actions[s]}"' for s, seg in enumerate(rows)] + [
        f"long.mp4,push the box,push/left,{PAST_END[unit][0]},",
        "long.mp4,push the box,push/left,later,3,",
    ]
    names = "video_file,narration,label,start_sec,end_sec,action" if unit == "seconds" else None
    manifest = tmp_path / "clips.csv"
    manifest.write_text("\n".join([names or "path,instruction,label,start,end,action", *lines]) + "\n")
    cfg = make_config(tmp_path, tracking_uri, format="manifest", manifest=str(manifest), segment_unit=unit)
    if names:
        cfg.dataset.columns = {
            "path": "video_file",
            "instruction": "narration",
            "start": "start_sec",
            "end": "end_sec",
        }
    cfg.pairs.interval, cfg.pairs.per_clip, cfg.decode.backend = 4, "all", backend
    result = prepare(cfg)

    pairs = pq.read_table(result.output_dir / "pairs").to_pylist()
    by_clip: dict[str, list[dict]] = {}
    for row in pairs:
        by_clip.setdefault(row["clip_id"], []).append(row)
    assert len(by_clip) == 3
    for (first, stop), action, clip_rows in zip(
        frames,
        actions,
        (by_clip[c] for c in sorted(by_clip, key=lambda c: by_clip[c][0]["index_t"])),
        strict=True,
    ):
        assert sorted(r["index_t"] for r in clip_rows) == list(range(first, stop - 4))  # n - k pairs, inside
        for r in clip_rows:
            assert first <= r["index_t"] < r["index_tk"] == r["index_t"] + 4 < stop
            assert r["num_frames"] == 64 and r["action"] == pytest.approx(action)
            assert (
                abs(frame_number(r, "frame_t") - r["index_t"]) < 1
                and abs(frame_number(r, "frame_tk") - r["index_tk"]) < 1
            )
    rejects = pq.read_table(result.output_dir / "rejects.parquet").to_pylist()
    assert sorted((r["stage"], r["reason"]) for r in rejects) == [
        ("decode", PAST_END[unit][1]),
        ("read", "row 6: start 'later' is not a number"),
    ]
    assert {r["path"] for r in rejects} == {str(tmp_path / "long.mp4"), f"{manifest}:6"}
    assert (result.summary["clips_kept"], result.summary["clips_rejected"]) == (3, 2)


def test_a_mapped_column_the_manifest_lacks_fails_before_work(tmp_path, tracking_uri):
    manifest = tmp_path / "clips.csv"
    manifest.write_text("video_file,narration\nv.mp4,open the drawer\n")
    cfg = make_config(tmp_path, tracking_uri, format="manifest", manifest=str(manifest))
    cfg.dataset.columns = {"path": "video_file", "instruction": "text"}
    with pytest.raises(
        UserError,
        match=r"clips.csv: dataset.columns.instruction=text names a column the manifest lacks \(has narration, video_file\)",
    ):
        prepare(cfg)
    assert not (tmp_path / "out").exists()
