"""Latent labeling: the stage-1 export over prepared pairs with a Ray Data actor pool."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conla.config import ConfigError, build
from conla.models.io import LAM_KIND, save_export
from conla.train.latents import LabelLatentsConfig, label_latents, token_summary


@pytest.fixture(scope="module")
def export(lam_export):
    return lam_export


def config(data, export, out, uri) -> LabelLatentsConfig:
    return build(
        LabelLatentsConfig,
        {
            "data": {"dir": str(data)},
            "init": {"from": str(export)},
            "inference": {"batch_size": 8, "workers": 2, "cpus_per_worker": 0.5},
            "output": {"dir": str(out)},
            "tracking": {"uri": uri},
        },
    )


def test_latents_are_readable_by_ray_data_and_datasets(ray_cluster, prepared, export, tmp_path, tracking_uri):
    import datasets
    import pyarrow.parquet as pq

    from conla.data.frames import decode_frame
    from conla.models.io import load_lam

    result = label_latents(config(prepared, export, tmp_path / "out", tracking_uri))
    folder = tmp_path / "out" / "latents"
    pairs = pq.read_table(prepared / "pairs").num_rows
    assert result["pairs"] == pairs

    rows = ray_cluster.data.read_parquet(str(folder)).take_all()
    assert len(rows) == pairs
    hf = datasets.load_dataset(
        "parquet", data_files=str(folder / "*.parquet"), split="train", cache_dir=str(tmp_path / "hf")
    )
    assert len(hf) == pairs and {"clip_id", "index_t", "frame_t", "instruction", "latent"} <= set(
        hf.column_names
    )
    assert all(len(r["latent"]) == 4 and min(r["latent"]) >= 0 and max(r["latent"]) < 8 for r in hf)

    # The stored tokens are the model's tokens for that pair.
    model = load_lam(export)
    source = {(r["clip_id"], r["index_t"]): r for r in pq.read_table(prepared / "pairs").to_pylist()}
    row = rows[0]
    pair = source[(row["clip_id"], row["index_t"])]
    frames = [
        decode_frame(pair[k], pair["encoding"], pair["height"], pair["width"])
        for k in ("frame_t", "frame_tk")
    ]
    o_t, o_tk = (
        torch.from_numpy(np.ascontiguousarray(f)).permute(2, 0, 1)[None].float() / 255 for f in frames
    )
    assert model.latent_actions(o_t, o_tk)[0].tolist() == list(row["latent"])
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert sum(summary["per_position"][0]) == pairs and (tmp_path / "out" / "latent_histogram.png").is_file()


def test_wrong_checkpoint_kind_and_size_fail_before_work(prepared, tmp_path, tracking_uri):
    from conla.models.lam import LatentActionModel, lam_config

    policy = tmp_path / "policy"
    save_export(policy, "conla-policy", lam_config("debug"), {})
    with pytest.raises(ConfigError, match="this is a conla-policy export, expected conla-lam"):
        label_latents(config(prepared, policy, tmp_path / "out", tracking_uri))
    mid = tmp_path / "mid"
    cfg = lam_config("mid")
    save_export(mid, LAM_KIND, cfg, LatentActionModel(cfg).state_dict())
    with pytest.raises(ConfigError, match="holds 64 px pairs but the stage-1 model takes 128 px"):
        label_latents(config(prepared, mid, tmp_path / "out", tracking_uri))
    continuous = tmp_path / "continuous"  # the diagnostic without a quantizer: its codes fed nothing
    cfg = lam_config("debug", quantizer="none")
    save_export(continuous, LAM_KIND, cfg, LatentActionModel(cfg).state_dict())
    with pytest.raises(ConfigError, match="model.quantizer=none"):
        label_latents(config(prepared, continuous, tmp_path / "out", tracking_uri))
    assert not (tmp_path / "out").exists()


def test_token_summary():
    tokens = np.array([[0, 1, 2, 3], [0, 1, 2, 3], [7, 7, 7, 7]])
    summary = token_summary(tokens, 8)
    assert summary["distinct_sequences"] == 2 and summary["per_position"][0][0] == 2
    assert 0 < summary["code_entropy_bits"] <= 3


def test_pairs_are_read_as_several_blocks_so_every_actor_gets_work(ray_cluster, prepared):
    """Ray 2.60's default Parquet reader packed all pair files into one block: one actor did all the work."""
    import ray

    from conla.data.tables import pairs_path, read_parquet_blocks

    files = list(pairs_path(prepared).glob("*.parquet"))
    ctx = ray.data.DataContext.get_current()
    before = ctx.use_datasource_v2
    ds = read_parquet_blocks(str(pairs_path(prepared)))
    assert ctx.use_datasource_v2 == before  # switched for this read only
    blocks = ds.materialize().num_blocks()
    assert blocks >= len(files) >= 2


def test_a_collapsed_export_is_refused_with_its_codebook_usage(ray_cluster, prepared, tmp_path, tracking_uri):
    """Every pair gets the same sequence when all codes are equal: nothing reaches stage 2."""
    from conla.models.lam import LatentActionModel, lam_config
    from conla.train.latents import SingleSequenceError

    torch.manual_seed(0)
    lam = lam_config("debug")
    state = LatentActionModel(lam).state_dict()
    state["quantizer.codebook"] = torch.zeros_like(state["quantizer.codebook"])  # argmin: code 0
    state["quantizer.usage_ema"] = torch.tensor([1.0] + [0.0] * 7)
    collapsed = save_export(tmp_path / "collapsed", LAM_KIND, lam, state).parent
    out = tmp_path / "out"
    with pytest.raises(SingleSequenceError) as err:
        label_latents(config(prepared, collapsed, out, tracking_uri))
    message = str(err.value)
    assert str(collapsed) in message and "1 of 8 codes live" in message and "(0 0 0 0" in message
    assert not (out / "latents").exists() and not (out / "summary.json").exists()
