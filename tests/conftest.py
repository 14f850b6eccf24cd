"""Shared fixtures: one real local Ray cluster per test session, the real data folder, a sample, a
counterfactual set."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The object-storage tests' S3 server (moto's standalone server, started by tests/storage/conftest.py
# on first use). Its address and test credentials are fixed when the session starts so that the
# shared Ray cluster hands them to every worker, whichever test starts the cluster.
S3_PORT = _free_port()
S3_ENV = {
    "AWS_ENDPOINT_URL": f"http://127.0.0.1:{S3_PORT}",
    "AWS_ACCESS_KEY_ID": "conla-test",
    "AWS_SECRET_ACCESS_KEY": "conla-test-secret",
    "AWS_REGION": "us-east-1",
}


def real_data(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real sample data not found at {path} (it lives in ../shared/data beside the repo)")
    return path


@pytest.fixture(scope="session")
def ray_cluster():
    """A real local Ray cluster shared by every test that needs one."""
    import ray

    os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")
    if not ray.is_initialized():
        # Ray's processes inherit this process's environment and working directory at init: a test that
        # monkeypatched MLFLOW_TRACKING_URI or chdir'ed would otherwise leak both into every later worker.
        saved_uri, saved_cwd = os.environ.pop("MLFLOW_TRACKING_URI", None), os.getcwd()
        os.chdir(REPO)
        try:
            ray.init(
                address="local",
                num_cpus=4,
                include_dashboard=False,
                logging_level="ERROR",
                runtime_env={"env_vars": S3_ENV},
            )
        finally:
            os.chdir(saved_cwd)
            if saved_uri is not None:
                os.environ["MLFLOW_TRACKING_URI"] = saved_uri
    ray.data.DataContext.get_current().enable_progress_bars = False
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def sample_dir(tmp_path_factory) -> Path:
    """The synthetic sample (both layouts, with every kind of corrupt entry), generated once."""
    from conla.data.sample import generate_sample

    out = tmp_path_factory.mktemp("sample")
    generate_sample(out, clips=12, seed=0, corrupt=5, video_size=(96, 72), bridge_size=(64, 64))
    return out


@pytest.fixture()
def tracking_uri(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


@pytest.fixture(scope="session")
def prepared(ray_cluster, sample_dir, tmp_path_factory):
    """The SSv2 sample prepared at the debug model's 64 px."""
    from conla.config import build
    from conla.data.config import PrepareConfig
    from conla.data.prepare import prepare
    from conla.data.sample import dataset_section

    out = tmp_path_factory.mktemp("prepared")
    cfg = build(
        PrepareConfig,
        {
            "dataset": dataset_section(sample_dir, "ssv2"),
            "pairs": {"size": 64, "per_clip": 4},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
        },
    )
    prepare(cfg)
    return out


@pytest.fixture(scope="session")
def lam_export(tmp_path_factory):
    """The export of a random (seed 0) debug LAM, as `conla stage1` writes one; read-only. Its codebook
    starts on encoder outputs, as stage 1 starts it on its first batch (here of random pairs): random
    codes far from the data would give every pair the same sequence, which latent labeling refuses."""
    import torch

    from conla.models.io import LAM_KIND, save_export
    from conla.models.lam import LatentActionModel, lam_config

    torch.manual_seed(0)
    lam = lam_config("debug")
    model = LatentActionModel(lam).eval()
    o_t = torch.rand(16, 3, lam.image_size, lam.image_size)
    model.start_codebook(o_t, (o_t + 0.2 * torch.rand_like(o_t)).clamp(0, 1))
    export = tmp_path_factory.mktemp("lam-export")
    save_export(export, LAM_KIND, lam, model.state_dict())
    return export


@pytest.fixture(scope="session")
def latents(ray_cluster, prepared, lam_export, tmp_path_factory):
    """The prepared SSv2 sample labeled with latent actions by the random debug LAM of `lam_export`."""
    from conla.config import build
    from conla.train.latents import LabelLatentsConfig, label_latents

    out = tmp_path_factory.mktemp("latents")
    cfg = build(
        LabelLatentsConfig,
        {
            "data": {"dir": str(prepared)},
            "init": {"from": str(lam_export)},
            "inference": {"batch_size": 16, "workers": 1},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
        },
    )
    label_latents(cfg)
    return out


@pytest.fixture(scope="session")
def counterfactual_dir(tmp_path_factory) -> Path:
    """A counterfactual set: 4 groups of 3 SSv2-layout clips (48 frames, 96x72), generated once."""
    from conla.data.counterfactual import generate_counterfactuals

    out = tmp_path_factory.mktemp("counterfactual")
    generate_counterfactuals(out, groups=4, seed=0, video_size=(96, 72))
    return out


@pytest.fixture(scope="session")
def counterfactual_prepared(ray_cluster, counterfactual_dir, tmp_path_factory):
    """The counterfactual set prepared at the debug model's 64 px, 4 uniform pairs per clip."""
    from conla.config import build
    from conla.data.config import PrepareConfig
    from conla.data.prepare import prepare
    from conla.data.sample import dataset_section

    out = tmp_path_factory.mktemp("counterfactual-prepared")
    cfg = build(
        PrepareConfig,
        {
            "dataset": {**dataset_section(counterfactual_dir, "ssv2"), "name": "counterfactual"},
            "pairs": {"size": 64, "per_clip": 4},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
        },
    )
    prepare(cfg)
    return out


@pytest.fixture(scope="session")
def bridge_prepared(ray_cluster, sample_dir, tmp_path_factory):
    """The Bridge-layout sample (frames with 7-D robot actions) prepared at the debug policy's 64 px."""
    from conla.config import build
    from conla.data.config import PrepareConfig
    from conla.data.prepare import prepare
    from conla.data.sample import dataset_section

    out = tmp_path_factory.mktemp("bridge-prepared")
    cfg = build(
        PrepareConfig,
        {
            "dataset": dataset_section(sample_dir, "bridge"),
            "pairs": {"size": 64, "per_clip": 4},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
        },
    )
    prepare(cfg)
    return out
