"""Readers: SSv2, Bridge raw layout, manifests; on generated fixtures and on the real samples."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from conla.data.clips import Clip, Reject
from conla.data.readers import BridgeReader, ManifestReader, SSv2Reader
from conla.data.readers.bridge import load_actions, load_pickle
from conla.data.readers.ssv2 import DatasetError, class_of, fill_template, load_labels
from tests.conftest import real_data


def split(records):
    records = list(records)
    return [r for r in records if isinstance(r, Clip)], [r for r in records if isinstance(r, Reject)]


def test_fill_template():
    assert (
        fill_template("Putting [something] on [something]", ["a cup", "the table"])
        == "putting a cup on the table"
    )


def test_real_ssv2_validation_maps_to_174_classes():
    labels = load_labels(real_data("ssv2", "annotations", "something-something-v2-labels.json"))
    entries = json.loads(
        real_data("ssv2", "annotations", "something-something-v2-validation.json").read_text()
    )
    assert len(labels) == 174
    ids = {class_of(e, labels)[0] for e in entries}
    assert ids == set(range(174))
    assert class_of({"template": "Pushing [something] from left to right"}, labels) == (
        93,
        "Pushing something from left to right",
    )


def test_ssv2_reader_on_sample(sample_dir):
    root = sample_dir / "ssv2"
    reader = SSv2Reader(root / "videos", root / "labels.json", root / "train.json")
    clips, rejects = split(reader.read())
    corrupt = json.loads((root / "corrupt.json").read_text())
    assert len(clips) == 12 + len(corrupt) - 1  # every corrupt entry but the missing file is a clip to decode
    assert [r.reason for r in rejects] == ["video file not found"]
    first = clips[0]
    assert (
        first.class_name in reader.class_names()
        and reader.class_names().index(first.class_name) == first.class_id
    )
    assert first.instruction and first.motion_path and first.path.endswith(".webm")


def test_ssv2_labels_that_do_not_match_the_annotations(sample_dir, tmp_path):
    root = sample_dir / "ssv2"
    wrong = tmp_path / "labels.json"
    wrong.write_text(json.dumps({"Closing something": "0", "Opening something": "1"}))
    clips, rejects = split(SSv2Reader(root / "videos", wrong, root / "train.json").read())
    assert clips == []
    assert all("is not in the labels JSON" in r.reason and str(wrong) in r.reason for r in rejects)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"Closing something": "0", "Opening something": "5"}))
    with pytest.raises(DatasetError, match="indices must be 0..1"):
        list(SSv2Reader(root / "videos", bad, root / "train.json").read())
    bad.write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        list(SSv2Reader(root / "videos", bad, root / "train.json").read())


def test_real_bridge_trajectories_with_actions():
    root = real_data("bridge", "raw_sample")
    clips, rejects = split(BridgeReader(root).read())
    assert len(clips) == 25 and rejects == []
    instructions = {c.instruction for c in clips}
    assert "put carrot on plate" in instructions
    for clip in clips:
        actions = load_actions(clip.actions_path, num_frames=10)
        assert actions.shape == (9, 7) and np.isfinite(actions).all()
        assert ((actions[:, 6] >= 0) & (actions[:, 6] <= 1)).all()  # gripper opening in [0, 1]


def test_bridge_bad_trajectories(tmp_path):
    traj = tmp_path / "scene" / "task" / "date" / "raw" / "traj_group0"
    for name, lang in [
        ("traj0", b"move the cup left\n"),
        ("traj1", b"\xff\xfe bad"),
        ("traj2", None),
        ("traj3", b"x"),
    ]:
        (traj / name / "images0").mkdir(parents=True)
        if lang is not None:
            (traj / name / "lang.txt").write_bytes(lang)
    (traj / "traj3" / "images0").rmdir()
    clips, rejects = split(BridgeReader(tmp_path).read())
    assert [c.clip_id.split("/")[-1] for c in clips] == ["traj0"]
    reasons = {r.clip_id.split("/")[-1]: r.reason for r in rejects}
    assert "not valid UTF-8" in reasons["traj1"]
    assert reasons["traj2"] == "lang.txt not found (no instruction)"
    assert "camera folder images0/ not found" in reasons["traj3"]


def test_actions_validation(tmp_path):
    path = tmp_path / "policy_out.pkl"
    path.write_bytes(pickle.dumps([{"actions": np.zeros(7)} for _ in range(4)]))
    assert load_actions(path, num_frames=5).shape == (4, 7)
    with pytest.raises(ValueError, match="has 4 actions for 9 frames"):
        load_actions(path, num_frames=9)
    path.write_bytes(pickle.dumps([{"actions": np.zeros(6)}]))
    with pytest.raises(ValueError, match=r"shape \(1, 6\)"):
        load_actions(path)
    path.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="cannot be read"):
        load_actions(path)


def test_pickles_cannot_run_code(tmp_path):
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo pwned",))

    path = tmp_path / "policy_out.pkl"
    path.write_bytes(pickle.dumps([{"actions": Evil()}]))
    with pytest.raises(pickle.UnpicklingError, match="refusing to load"):
        load_pickle(path)
    with pytest.raises(ValueError, match="refusing to load"):
        load_actions(path)


@pytest.mark.parametrize("suffix", [".csv", ".jsonl", ".parquet"])
def test_manifest_formats(tmp_path, suffix):
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    (tmp_path / "a.mp4").write_bytes(b"x")
    (tmp_path / "b.mp4").write_bytes(b"x")
    rows = [
        {"path": "a.mp4", "instruction": "push the cup left", "label": "push/left"},
        {"path": "b.mp4", "instruction": "lift the box", "label": ""},
        {"path": "missing.mp4", "instruction": "x", "label": ""},
    ]
    path = tmp_path / f"m{suffix}"
    table = pa.Table.from_pylist(rows)
    if suffix == ".csv":
        pcsv.write_csv(table, path)
    elif suffix == ".jsonl":
        path.write_text("\n".join(json.dumps(r) for r in rows))
    else:
        pq.write_table(table, path)
    clips, rejects = split(ManifestReader(path).read())
    assert [(c.clip_id, c.class_name) for c in clips] == [("a", "push/left"), ("b", None)]
    assert [(r.clip_id, r.reason) for r in rejects] == [("missing", "video file not found")]


def test_manifest_errors_name_the_file(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("file,text\na.mp4,hi\n")
    with pytest.raises(DatasetError, match=r"m.csv: manifest lacks column\(s\) instruction, path"):
        list(ManifestReader(path).read())
    (tmp_path / "m.txt").write_text("x")
    with pytest.raises(DatasetError, match="must be .csv, .jsonl or .parquet"):
        list(ManifestReader(tmp_path / "m.txt").read())


def write_csv(path, header: str, *lines: str):
    path.write_text("\n".join([header, *lines]) + "\n")
    return path


def test_manifest_segments_give_a_clip_per_row_and_bad_rows_are_rejects(tmp_path):
    (tmp_path / "long.mp4").write_bytes(b"x")
    manifest = write_csv(
        tmp_path / "m.csv",
        "path,instruction,start,end,action",
        'long.mp4,push the cup left,0,2.5,"[0, 0, 0, 0, 0, 0, 1]"',
        "long.mp4,lift the box,2.5,6,",
        "long.mp4,put the box down,6,,",
        "long.mp4,bad start,soon,8,",
        "long.mp4,backwards,5,3,",
        "long.mp4,negative,-1,3,",
        'long.mp4,short action,0,1,"[1, 2]"',
    )
    clips, rejects = split(ManifestReader(manifest).read())
    assert [(c.clip_id, c.start, c.end) for c in clips] == [
        ("long@0s-2.5s", 0.0, 2.5),
        ("long@2.5s-6s", 2.5, 6.0),
        ("long@6s-end", 6.0, None),
    ]
    assert clips[0].action == [0, 0, 0, 0, 0, 0, 1.0] and clips[1].action is None
    assert all(c.segment_unit == "seconds" and c.path == str(tmp_path / "long.mp4") for c in clips)
    assert [(r.path, r.reason) for r in rejects] == [
        (f"{manifest}:5", "row 5: start 'soon' is not a number"),
        (f"{manifest}:6", "row 6: start 5 is not before end 3"),
        (f"{manifest}:7", "row 7: start -1 is negative"),
        (f"{manifest}:8", "row 8: action has 2 values, expected 7"),
    ]


def test_manifest_segments_in_frames_must_be_whole(tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"x")
    manifest = write_csv(tmp_path / "m.csv", "path,instruction,start,end", "v.mp4,a,0,16", "v.mp4,b,16.5,40")
    clips, rejects = split(ManifestReader(manifest, segment_unit="frames").read())
    assert [c.clip_id for c in clips] == ["v@0f-16f"]
    assert [r.reason for r in rejects] == [
        "row 3: start 16.5 is not a whole frame index (dataset.segment_unit=frames)"
    ]


def test_manifest_columns_map_other_names(tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"x")
    header = "video_file,narration,start_sec,end_sec,path"
    manifest = write_csv(tmp_path / "m.csv", header, "v.mp4,open the drawer,1,3,ignored.mp4")
    mapping = {"path": "video_file", "instruction": "narration", "start": "start_sec", "end": "end_sec"}
    clips, rejects = split(ManifestReader(manifest, columns=mapping).read())
    assert rejects == [] and [(c.clip_id, c.instruction, c.start, c.end) for c in clips] == [
        ("v@1s-3s", "open the drawer", 1.0, 3.0)
    ]
    wrong = {**mapping, "start": "begin"}
    with pytest.raises(
        DatasetError, match=r"m.csv: dataset.columns.start=begin names a column the manifest lacks"
    ):
        list(ManifestReader(manifest, columns=wrong).read())


def test_manifest_columns_are_checked_in_the_config():
    from conla.config import ConfigError, build
    from conla.data.config import DatasetConfig

    cfg = build(DatasetConfig, {"format": "manifest", "manifest": "m.csv", "columns": {"path": "file"}})
    assert cfg.columns == {"path": "file"} and cfg.segment_unit == "seconds"
    bad = [
        ({"columns": {"video": "file"}}, "columns.video: not a manifest column"),
        ({"columns": {"path": "f", "clip_id": "f"}}, "mapped to two of our columns"),
        ({"segment_unit": "minutes"}, "segment_unit: must be one of 'seconds', 'frames'"),
    ]
    for extra, message in bad:
        with pytest.raises(ConfigError, match=message):
            build(DatasetConfig, {"format": "manifest", "manifest": "m.csv", **extra})
    with pytest.raises(ConfigError, match="columns: maps a manifest's column names; format 'bridge'"):
        build(DatasetConfig, {"format": "bridge", "root": "r", "columns": {"path": "file"}})
