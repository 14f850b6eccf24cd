"""The behaviour-cloning reference: it learns its training frames' actions, holds out stage 3's
trajectories, and its export acts like a stage-3 policy (``predict_action``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conla.models.bc import BC_CONFIG, BCNet, BCNetConfig, BCPolicy, is_bc_export, load_policy


def test_training_beats_the_median_on_its_frames_and_holds_out_stage3s_trajectories(
    bridge_prepared, tmp_path
):
    import pyarrow.parquet as pq

    from conla.data.tables import pairs_path
    from conla.train.bc import train_bc
    from conla.train.policy_data import split_clips

    report = train_bc(
        bridge_prepared, tmp_path / "export", steps=300, batch_size=32, seed=1, echo=lambda _: None
    )
    assert report["train"]["l1"] < 0.5 * report["train"]["l1_median"], report["train"]
    ids = pq.read_table(pairs_path(bridge_prepared), columns=["clip_id"]).column("clip_id").to_pylist()
    assert report["val"]["clips"] == len(split_clips(ids, 0.2, 1))
    assert report["train"]["clips"] + report["val"]["clips"] == len(set(ids))

    policy = load_policy(tmp_path / "export")
    assert isinstance(policy, BCPolicy) and is_bc_export(tmp_path / "export")
    meta = json.loads((tmp_path / "export" / BC_CONFIG).read_text())
    assert meta["kind"] == "bc" and meta["trained"]["steps"] == 300 and "val" in meta["evaluation"]
    frame = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)  # any camera size
    action = policy.predict_action(frame, "ignored")
    assert action.shape == (7,) and np.isfinite(action).all() and action[-1] in (0.0, 1.0)


def test_a_saved_policy_predicts_what_it_did_before_saving(tmp_path):
    import torch

    torch.manual_seed(0)
    policy = BCPolicy(BCNet(BCNetConfig()), mean=np.full(6, 0.01), std=np.full(6, 0.02))
    frames = np.random.default_rng(1).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    before = policy.predict_actions(frames)
    policy.save(tmp_path)
    np.testing.assert_allclose(BCPolicy.from_pretrained(tmp_path).predict_actions(frames), before, rtol=1e-6)


def test_a_folder_without_bc_json_is_not_taken_for_a_bc_export(tmp_path):
    from conla.models.policy import PolicyLoadError

    assert not is_bc_export(tmp_path)
    with pytest.raises(PolicyLoadError):  # read as a ConLA policy export, which it is not either
        load_policy(tmp_path)
