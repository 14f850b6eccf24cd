"""Stage-1 exports on disk: model.safetensors + export.json, the model.pt of earlier versions, and the
errors for a file that is corrupt or does not fit its config."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

from conla.models.io import LAM_KIND, ExportError, load_lam, read_export, read_lam, save_export
from conla.models.lam import LatentActionModel, lam_config

FRAMES = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
NEXT = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))


def model() -> LatentActionModel:
    torch.manual_seed(0)
    return LatentActionModel(lam_config("debug")).eval()


def save_old_export(folder: Path, lam: LatentActionModel) -> Path:
    """An export as versions before safetensors wrote it: one torch.save payload, export.json beside it."""
    folder.mkdir(parents=True)
    cfg = lam.cfg.to_dict()
    payload = {"kind": LAM_KIND, "config": cfg, "state_dict": lam.state_dict(), "meta": {"step": 3}}
    torch.save(payload, folder / "model.pt")
    (folder / "export.json").write_text(json.dumps({"kind": LAM_KIND, "config": cfg, "meta": {"step": 3}}))
    return folder


def assert_same_predictions(a: LatentActionModel, b: LatentActionModel) -> None:
    with torch.no_grad():
        assert torch.equal(a(FRAMES, NEXT).pred, b(FRAMES, NEXT).pred)
        assert torch.equal(a.latent_actions(FRAMES, NEXT), b.latent_actions(FRAMES, NEXT))


def test_an_export_is_safetensors_and_json_and_predicts_the_same(tmp_path):
    from safetensors import safe_open

    lam = model()
    file = save_export(tmp_path / "export", LAM_KIND, lam.cfg, lam.state_dict(), {"step": 3})
    assert sorted(p.name for p in file.parent.iterdir()) == ["export.json", "model.safetensors"]
    with safe_open(file, framework="pt") as handle:
        assert handle.metadata() == {"kind": LAM_KIND}
    info = json.loads((file.parent / "export.json").read_text())
    assert info == {"kind": LAM_KIND, "config": lam.cfg.to_dict(), "meta": {"step": 3}}
    assert_same_predictions(lam, load_lam(tmp_path / "export"))
    assert_same_predictions(lam, load_lam(file))  # the weights file itself, as init.from may name it
    assert read_export(tmp_path / "export", LAM_KIND)["meta"] == {"step": 3}
    save_export(tmp_path / "other", "conla-policy", lam.cfg, lam.state_dict())
    with pytest.raises(ExportError, match="this is a conla-policy export, expected conla-lam"):
        load_lam(tmp_path / "other")


def test_an_export_written_before_safetensors_still_loads(tmp_path):
    lam = model()
    old = save_old_export(tmp_path / "old", lam)
    assert_same_predictions(lam, load_lam(old))
    assert_same_predictions(lam, load_lam(old / "model.pt"))
    assert read_export(old, LAM_KIND)["meta"] == {"step": 3}
    # Exporting again into the same folder leaves one model in it, the new one.
    save_export(old, LAM_KIND, lam.cfg, lam.state_dict())
    assert sorted(p.name for p in old.iterdir()) == ["export.json", "model.safetensors"]
    # An old file that pickles more than tensors is refused and never run.
    torch.save(
        {"kind": LAM_KIND, "config": {}, "state_dict": {}, "meta": argparse.Namespace()}, old / "model.pt"
    )
    with pytest.raises(ExportError, match="model.pt: not a model export .* never loaded"):
        read_export(old / "model.pt", LAM_KIND)


def test_a_truncated_or_corrupt_file_is_refused_by_name(tmp_path):
    lam = model()
    file = save_export(tmp_path / "export", LAM_KIND, lam.cfg, lam.state_dict())
    weights = file.read_bytes()
    for broken in (weights[: len(weights) // 2], weights[:20], b"", b"not a model\n"):
        file.write_bytes(broken)
        with pytest.raises(
            ExportError, match=r"model.safetensors: not a readable model export \(truncated or corrupt: "
        ):
            load_lam(tmp_path / "export")
    old = save_old_export(tmp_path / "old", lam)
    data = (old / "model.pt").read_bytes()
    (old / "model.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ExportError, match=r"model.pt: not a readable model export \(truncated or corrupt: "):
        load_lam(old)
    file.write_bytes(weights)
    (file.parent / "export.json").write_text("{not json")
    with pytest.raises(ExportError, match="export.json: not valid JSON"):
        load_lam(file.parent)
    (file.parent / "export.json").unlink()
    with pytest.raises(ExportError, match="model.safetensors: no export.json beside it"):
        load_lam(file.parent)


def test_weights_that_do_not_fit_the_config_name_the_key_and_both_shapes(tmp_path):
    lam = model()
    file = save_export(tmp_path / "export", LAM_KIND, lam.cfg, lam.state_dict())
    info = json.loads((file.parent / "export.json").read_text())
    (file.parent / "export.json").write_text(json.dumps({**info, "config": {**info["config"], "width": 128}}))
    with pytest.raises(ExportError) as err:
        load_lam(file.parent)
    with pytest.raises(ExportError) as checked:  # the check a command runs before any work
        read_lam(file.parent)
    assert str(checked.value) == str(err.value)
    wider = LatentActionModel(lam_config("debug", width=128)).state_dict()
    first, weights = next((k, v) for k, v in lam.state_dict().items() if v.shape != wider[k].shape)
    shape, wide = tuple(weights.shape), tuple(wider[first].shape)
    assert str(err.value) == (
        f"{file}: the weights do not fit the model of export.json: {first} is {shape} in the file, {wide} in the model"
    )
    # Keys the model does not have, and keys the file lacks.
    (file.parent / "export.json").write_text(
        json.dumps({**info, "config": {**info["config"], "token_positions": False}})
    )
    with pytest.raises(ExportError, match="export.json: not in the model: decoder.token_pos$"):
        load_lam(file.parent)
    (file.parent / "export.json").write_text(json.dumps({**info, "config": {**info["config"], "depth": 3}}))
    with pytest.raises(ExportError, match="model.safetensors: export.json is not a LAM config .*depth"):
        read_lam(file.parent)
    state = lam.state_dict()
    del state["quantizer.codebook"]
    save_export(tmp_path / "short", LAM_KIND, lam.cfg, state)
    with pytest.raises(ExportError, match="missing from the file: quantizer.codebook$"):
        load_lam(tmp_path / "short")
    # The same check for a model.pt of an earlier version, against the config inside it.
    old = save_old_export(tmp_path / "old", lam)
    payload = torch.load(old / "model.pt", weights_only=True)
    torch.save({**payload, "config": lam_config("debug", width=128).to_dict()}, old / "model.pt")
    with pytest.raises(
        ExportError, match=r"model.pt: the weights do not fit the model of its config: .* in the file"
    ):
        load_lam(old)
