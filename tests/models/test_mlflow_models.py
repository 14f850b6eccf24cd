"""Exports as MLflow models: logged, registered, loaded back by URI with the same predictions, and
fetched for ``init.from`` from a real SQLite-backed MLflow store."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from conla.config import ConfigError, TrackingConfig


@pytest.fixture()
def store(tracking_uri, tmp_path, monkeypatch):
    """A fresh tracking store and model cache; MLFLOW_TRACKING_URI would win over both."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("CONLA_CACHE", str(tmp_path / "cache"))
    return TrackingConfig(uri=tracking_uri, experiment="models-tests")


def open_run(tracking: TrackingConfig, name: str):
    from conla.tracking import start_run

    return start_run(tracking, "test", tracking, name)


def frames(n: int, side: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def test_a_lam_export_is_registered_and_loads_back_by_uri_with_the_same_codes(lam_export, store, monkeypatch):
    import mlflow

    from conla.data.frames import frames_to_tensor
    from conla.models.io import load_lam
    from conla.models.mlflow_models import log_export
    from conla.tracking import fetch_model

    with open_run(store, "lam") as run:
        logged = log_export(run, lam_export, "conla-lam")
    assert logged.registered == "models:/conla-lam/1"
    o_t, o_tk = frames(6, 64, 0), frames(6, 64, 1)
    expected = load_lam(lam_export).latent_actions(
        frames_to_tensor(o_t, "cpu"), frames_to_tensor(o_tk, "cpu")
    )
    assert len(set(map(tuple, expected.tolist()))) > 1  # the comparison can tell models apart

    assert "MLFLOW_TRACKING_URI" not in os.environ  # logging left the process as it was
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store.uri)  # where mlflow.pyfunc.load_model looks
    for uri in (logged.registered, logged.run_uri, logged.model_uri):
        codes = mlflow.pyfunc.load_model(uri).predict({"o_t": o_t, "o_tk": o_tk})
        assert codes.dtype == np.int64 and np.array_equal(codes, expected.numpy()), uri
    model = mlflow.models.get_model_info(logged.registered)
    assert model.signature.inputs.input_names() == ["o_t", "o_tk"]

    folder = fetch_model(logged.registered, store)
    assert (folder / "model.safetensors").is_file() and (folder / "export.json").is_file()
    loaded = load_lam(folder)
    assert torch.equal(
        loaded.latent_actions(frames_to_tensor(o_t, "cpu"), frames_to_tensor(o_tk, "cpu")), expected
    )
    assert fetch_model(logged.run_uri, store) != folder  # cached per URI


def test_a_policy_export_is_registered_and_predicts_the_in_process_actions(tmp_path, store, monkeypatch):
    import mlflow
    import pandas as pd

    from conla.models.mlflow_models import log_export, png_bytes
    from conla.models.policy import ConLAPolicy
    from tests.serve.test_serve import make_export

    export = make_export(tmp_path / "policy", action_head=True)
    with open_run(store, "policy") as run:
        logged = log_export(run, export, "my-policy")
    assert logged.registered == "models:/my-policy/1"
    images = [frames(1, 48, seed)[0] for seed in range(3)]
    images.append(frames(1, 40, 9)[0])  # another size: predicted on its own
    texts = ["pick up the cup", "open the drawer", "push the block left", "wipe the table"]
    pngs = [png_bytes(image) for image in images]
    assert "MLFLOW_TRACKING_URI" not in os.environ  # logging left the process as it was
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store.uri)  # where mlflow.pyfunc.load_model looks
    actions = mlflow.pyfunc.load_model(logged.registered).predict(
        pd.DataFrame({"image": pngs, "instruction": texts})
    )
    policy = ConLAPolicy.from_pretrained(export)
    expected = np.stack(
        [policy.predict_action(image, text) for image, text in zip(images, texts, strict=True)]
    )
    assert actions.shape == (4, 7) and np.allclose(actions, expected, atol=1e-6)

    # `conla serve init.from=models:/...`: fetched from the store MLFLOW_TRACKING_URI names, then checked.
    from conla.config import build
    from conla.job import fetch_init
    from conla.serve.checks import check_export
    from conla.serve.config import ServeConfig

    cfg = build(ServeConfig, {"init": {"from": logged.registered}})
    assert fetch_init(cfg) == logged.registered
    folder, spec = check_export(cfg.init.from_)
    assert spec["head"] == "action" and (folder / "head.safetensors").is_file()


def test_model_uris_that_name_nothing_fail_naming_the_key(lam_export, store, tmp_path):
    from conla.models.io import read_lam
    from conla.tracking import fetch_model

    with pytest.raises(ConfigError, match=r"init.from: cannot fetch models:/conla-lam/7"):
        fetch_model("models:/conla-lam/7", store)
    with open_run(store, "not-a-model") as run:
        (tmp_path / "notes.txt").write_text("not a model")
        run.log_artifact(tmp_path / "notes.txt", "notes")
        run_id = run.run_id
    folder = fetch_model(f"runs:/{run_id}/notes", store)  # an artifact folder: the job's checks judge it
    assert (folder / "notes.txt").is_file()
    with pytest.raises(ValueError, match="no model.safetensors export found"):
        read_lam(folder)


def test_init_from_a_model_uri_is_fetched_before_the_checks(lam_export, prepared, store, tmp_path):
    from conla.job import fetch_init
    from conla.models.mlflow_models import log_export
    from conla.train.stage1 import check_stage1
    from tests.train.test_stage1 import stage1_config

    with open_run(store, "lam") as run:
        logged = log_export(run, lam_export, "conla-lam")
    cfg = stage1_config(prepared, tmp_path / "out", store.uri, **{"init.from": logged.registered})
    assert fetch_init(cfg) == logged.registered
    assert (tmp_path / "cache") in Path(cfg.init.from_).parents
    check_stage1(cfg)  # the fetched export fits model.*


def test_registered_model_names_are_checked():
    from conla.config import build

    with pytest.raises(ConfigError, match="registered_model"):
        build(TrackingConfig, {"registered_model": "a/b"})
