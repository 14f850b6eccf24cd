"""The declared tables are the tables the jobs write, and frames go to tensors and back unchanged."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from conla.data.frames import decode_pairs, encode_frame, frames_to_tensor, pair_tensors, tensor_to_frames
from conla.data.tables import (
    ACTION_DIMS,
    CLASSES_FILE,
    LATENTS_DIR,
    LATENTS_SUMMARY_FILE,
    PAIR_SCHEMA,
    PAIRS_DIR,
    latents_schema,
    pair_columns,
)


def written_schemas(folder):
    files = sorted(folder.glob("*.parquet"))
    assert files
    return [pq.ParquetFile(f).schema_arrow for f in files]


@pytest.mark.parametrize("fixture", ["prepared", "bridge_prepared"])
def test_prepare_writes_the_declared_pairs_table(fixture, request):
    out = request.getfixturevalue(fixture)
    for schema in written_schemas(out / PAIRS_DIR):
        assert schema.equals(PAIR_SCHEMA), f"{schema}\n!=\n{PAIR_SCHEMA}"
    assert (out / CLASSES_FILE).is_file()


def test_bridge_pairs_carry_declared_actions(bridge_prepared):
    actions = pq.read_table(bridge_prepared / PAIRS_DIR, columns=["action"]).column("action").to_pylist()
    assert actions and all(len(a) == ACTION_DIMS for a in actions)


def test_label_latents_writes_the_declared_latents_table(latents, bridge_prepared, lam_export, tmp_path):
    """Without actions (SSv2) the action column is stored as null; with them (Bridge) as list<double>."""
    from conla.config import build
    from conla.train.config import LabelLatentsConfig
    from conla.train.latents import label_latents

    for schema in written_schemas(latents / LATENTS_DIR):
        assert schema.equals(latents_schema(with_actions=False)), schema
    assert (latents / LATENTS_SUMMARY_FILE).is_file()

    cfg = build(
        LabelLatentsConfig,
        {
            "data": {"dir": str(bridge_prepared)},
            "init": {"from": str(lam_export)},
            "output": {"dir": str(tmp_path / "out")},
            "tracking": {"enabled": False},
        },
    )
    label_latents(cfg)
    for schema in written_schemas(tmp_path / "out" / LATENTS_DIR):
        assert schema.equals(latents_schema()), schema


def test_reader_columns_are_named_against_the_schema():
    assert pair_columns("class_id", "frame_t") == ["frame_t", "class_id"]  # the table's order
    with pytest.raises(KeyError, match="frame"):
        pair_columns("frame")


@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
def test_stored_frames_decode_to_the_model_tensors_and_back(encoding):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(2, 2, 8, 6, 3), dtype=np.uint8)
    if encoding == "jpeg":
        frames[:] = 128  # flat images survive JPEG exactly
    batch = {
        "frame_t": np.array([encode_frame(f, encoding) for f in frames[0]], dtype=object),
        "frame_tk": np.array([encode_frame(f, encoding) for f in frames[1]], dtype=object),
        "height": np.array([8, 8]),
        "width": np.array([6, 6]),
        "encoding": np.array([encoding] * 2, dtype=object),
        "class_id": np.array([3, 1], dtype=np.int32),
    }
    decoded = decode_pairs(batch)
    np.testing.assert_array_equal(decoded["frame_t"], frames[0])
    o_t, o_tk, labels = pair_tensors(decoded, "cpu")
    assert o_t.shape == (2, 3, 8, 6) and float(o_t.min()) >= 0 and float(o_t.max()) <= 1
    assert labels.tolist() == [3, 1]
    np.testing.assert_array_equal(tensor_to_frames(o_tk), frames[1])
    np.testing.assert_array_equal(tensor_to_frames(frames_to_tensor(frames[0], "cpu")), frames[0])
