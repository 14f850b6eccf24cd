"""``conla simulate`` and ``conla sim-demos`` in the real simulator (ManiSkill3 on SAPIEN's CPU
backends, rendered with the project's lavapipe). Nothing here skips: without the [sim] extra or the
Vulkan driver these tests fail, saying what is missing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conla.config import UserError, build

REPO = Path(__file__).resolve().parents[2]
INSTRUCTION = "move the red cube to the green goal"


@pytest.fixture(scope="module")
def export(tmp_path_factory) -> Path:
    """A tiny random stage-3 export (the debug policy with an action head fitted on small deltas)."""
    import torch

    from conla.models.actions import ActionBins
    from conla.models.policy import ConLAPolicy

    torch.manual_seed(0)
    policy = ConLAPolicy.build("debug")
    actions = np.random.default_rng(0).uniform(-0.02, 0.02, size=(200, 7))
    actions[:, 6] = actions[:, 6] > 0
    policy.set_action_head(ActionBins.fit(actions))
    return policy.save_pretrained(tmp_path_factory.mktemp("stage3") / "export")


def test_the_controller_moves_its_target_by_the_mapped_bridge_action():
    """Round trip through the simulator: the arm controller's new target pose differs from the end
    effector's pose by exactly the Bridge action that was mapped to it."""
    from conla.sim.actions import bridge_to_controller, limits_of, pose_delta
    from conla.sim.config import SimEnvConfig
    from conla.sim.envs import make_env

    env = make_env("PickCube-v1", SimEnvConfig(image_size=32), "pd_ee_delta_pose", obs_mode="state")
    try:
        env.reset(seed=0)
        limits = limits_of(env)
        assert limits.normalized and limits.pos_upper == pytest.approx(0.1)
        arm = env.unwrapped.agent.controller.controllers["arm"]
        for action in (
            [0.02, -0.01, 0.03, 0.05, -0.03, 0.04, 1.0],
            [-0.05, 0.0, 0.01, -0.02, 0.06, -0.05, 0.0],
        ):
            before = arm.ee_pose_at_base
            env.step(bridge_to_controller(np.array(action), limits))
            target = arm._target_pose
            moved = pose_delta(
                before.p[0].numpy(), before.q[0].numpy(), target.p[0].numpy(), target.q[0].numpy()
            )
            np.testing.assert_allclose(moved, action[:6], atol=1e-5)
    finally:
        env.close()


def test_without_the_vulkan_driver_the_error_says_how_to_get_it(monkeypatch, tmp_path):
    from conla.sim.vulkan import ensure_vulkan

    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    monkeypatch.setenv("CONLA_VULKAN_DIR", str(tmp_path))
    with pytest.raises(UserError, match="make install"):
        ensure_vulkan("cpu")
    (tmp_path / "lvp_icd.json").write_text("{}")
    assert ensure_vulkan("cpu") == str(tmp_path / "lvp_icd.json")
    assert os.environ["VK_ICD_FILENAMES"] == str(tmp_path / "lvp_icd.json")


def test_the_bridge_config_without_its_assets_fails_before_any_work_and_never_prompts(export, tmp_path):
    """configs/sim/simpler_bridge.yaml on a machine without the bridge_v2_real2sim pack: exit 2 with the
    pack's name and the download command, no output folder, no MLflow run, no (y|n) prompt."""
    out = tmp_path / "out"
    env = {
        **os.environ,
        "MS_ASSET_DIR": str(tmp_path / "assets"),
        "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/m.db",
    }
    proc = subprocess.run(
        [sys.executable, "-m", "conla.cli", "simulate", "-c", "configs/sim/simpler_bridge.yaml",
         f"init.from={export}", f"output.dir={out}"],
        cwd=REPO, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "bridge_v2_real2sim" in proc.stderr and "widowx250s" in proc.stderr
    assert "python -m mani_skill.utils.download_asset bridge_v2_real2sim" in proc.stderr
    assert "PutEggplantInBasketScene-v1" in proc.stderr
    assert "(y|n)" not in proc.stdout + proc.stderr and "EOFError" not in proc.stderr
    assert not out.exists() and not (tmp_path / "m.db").exists()


def test_a_task_that_is_not_in_maniskill_fails_at_the_check(export, tmp_path):
    from conla.sim.config import SimulateConfig
    from conla.sim.simulate import check_simulate

    cfg = build(SimulateConfig, {"init": {"from": str(export)}, "tasks": [{"env_id": "PickCub-v1"}]})
    with pytest.raises(UserError, match="PickCub-v1: not a ManiSkill3 task.*PickCube-v1"):
        check_simulate(cfg)


@pytest.mark.slow
def test_one_closed_loop_episode_of_a_tiny_export_reaches_mlflow(ray_cluster, export, tmp_path):
    from mlflow.tracking import MlflowClient

    from conla.sim.config import SimulateConfig
    from conla.sim.simulate import run_simulate

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = build(
        SimulateConfig,
        {
            "init": {"from": str(export)},
            "tasks": [{"env_id": "PickCube-v1", "episodes": 1, "max_steps": 4, "instruction": INSTRUCTION}],
            "env": {"image_size": 32},
            "actors": {"num_actors": 1},
            "videos": 1,
            "device": "cpu",
            "output": {"dir": str(tmp_path / "out")},
            "tracking": {"uri": uri},
        },
    )
    result = run_simulate(cfg)
    (task,) = result.tasks
    assert task["task"] == "PickCube-v1" and task["episodes"] == 1 and task["failed"] == 0
    assert task["success_rate"] in (0.0, 1.0) and task["grasp_rate"] in (0.0, 1.0)  # PickCube has is_grasped
    (row,) = result.episodes
    assert row["steps"] == 4 and row["seed"] == 0 and row["instruction"] == INSTRUCTION and not row["error"]
    assert "| PickCube-v1 | 1 |" in (tmp_path / "out" / "results.md").read_text()
    assert (tmp_path / "out" / "videos" / "PickCube-v1_ep0.mp4").stat().st_size > 0

    client = MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("conla").experiment_id])
    assert run.data.metrics["PickCube-v1/success_rate"] == task["success_rate"]
    assert run.data.metrics["PickCube-v1/episodes"] == 1.0
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"results.md", "results.csv", "episodes.csv", "videos"} <= artifacts
    assert [a.path for a in client.list_artifacts(run.info.run_id, "videos")] == [
        "videos/PickCube-v1_ep0.mp4"
    ]


@pytest.mark.slow
def test_sim_demos_write_trajectories_that_prepare_and_stage3_take(ray_cluster, tmp_path):
    import torch

    from conla.data.config import PrepareConfig
    from conla.data.prepare import prepare
    from conla.data.readers.bridge import load_actions
    from conla.models.policy import ConLAPolicy
    from conla.sim.config import SimDemosConfig
    from conla.sim.demos import run_sim_demos
    from conla.train.policy_config import Stage3Config
    from conla.train.policy_train import run_stage3

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    demos = run_sim_demos(
        build(
            SimDemosConfig,
            {
                "task": {"env_id": "PickCube-v1", "instruction": INSTRUCTION, "max_steps": 100},
                "env": {"image_size": 64},
                "demos": 1,
                "max_attempts": 3,
                "output": {"dir": str(tmp_path / "demos")},
                "tracking": {"uri": uri},
            },
        )
    )
    assert demos.written == 1 and demos.attempts == demos.written + demos.failed_plans + demos.unsuccessful
    (traj,) = demos.root.rglob("traj0")
    frames = sorted((traj / "images0").glob("im_*.jpg"))
    actions = load_actions(traj / "policy_out.pkl", len(frames))
    assert len(actions) == demos.steps[0] and (actions[:, 6] == 0).any() and (actions[:, 6] == 1).any()
    assert np.abs(actions[:, :3]).max() <= 0.03 + 1e-9  # the screw moves' step, in metres
    assert (traj / "lang.txt").read_text().splitlines()[0] == INSTRUCTION

    prepared = prepare(
        build(
            PrepareConfig,
            {
                "dataset": {"format": "bridge", "root": str(demos.root)},
                "pairs": {"size": 64, "interval": 1, "per_clip": "all"},
                "labeling": {"min_class_count": 1},
                "output": {"dir": str(tmp_path / "prepared")},
                "tracking": {"enabled": False},
            },
        )
    )
    assert prepared.summary["clips_rejected"] == 0 and prepared.summary["pairs_written"] == len(actions)

    torch.manual_seed(0)
    stage2 = ConLAPolicy.build("debug").save_pretrained(tmp_path / "stage2")
    stage3 = run_stage3(
        build(
            Stage3Config,
            {
                "model": {"preset": "debug"},
                "init": {"from": str(stage2)},
                "optim": {"steps": 2, "batch_size": 8},
                "data": {"dir": str(tmp_path / "prepared"), "val_fraction": 0.0},
                "scaling": {"num_workers": 2, "cpus_per_worker": 0.5},
                "checkpoint": {"every": 2},
                "output": {"dir": str(tmp_path / "stage3")},
                "tracking": {"uri": uri},
            },
        )
    )
    policy = ConLAPolicy.from_pretrained(stage3.export_dir)
    assert policy.bins.dims == 7
    np.testing.assert_allclose(policy.bins.low[:6], actions[:, :6].min(axis=0), atol=1e-9)


def test_show_goal_puts_pickcubes_goal_marker_in_the_camera_frames():
    from conla.sim.config import SimEnvConfig
    from conla.sim.envs import camera_frame, make_env

    def goal_pixels(show: bool, seed: int) -> int:
        env = make_env("PickCube-v1", SimEnvConfig(image_size=64, show_goal=show), "pd_ee_delta_pose")
        try:
            obs, _ = env.reset(seed=seed)
            obs, *_ = env.step(np.zeros(7, dtype=np.float32))  # and it stays shown after a step
            f = camera_frame(obs).astype(int)
            return int(((f[..., 1] > 150) & (f[..., 0] < 80) & (f[..., 2] < 80)).sum())  # the green sphere
        finally:
            env.close()

    assert goal_pixels(False, 1) == 0  # ManiSkill hides it from the sensors
    assert goal_pixels(True, 1) >= 3


def test_the_behaviour_cloning_reference_runs_in_closed_loop(ray_cluster, tmp_path):
    import torch

    from conla.models.bc import BCNet, BCNetConfig, BCPolicy
    from conla.sim.config import SimulateConfig
    from conla.sim.simulate import run_simulate

    torch.manual_seed(0)
    export = BCPolicy(BCNet(BCNetConfig()), np.zeros(6), np.full(6, 0.01)).save(tmp_path / "bc")
    cfg = build(
        SimulateConfig,
        {
            "init": {"from": str(export)},
            "tasks": [{"env_id": "PickCube-v1", "episodes": 1, "max_steps": 3, "instruction": INSTRUCTION}],
            "env": {"image_size": 32, "show_goal": True},
            "actors": {"num_actors": 1},
            "videos": 0,
            "device": "cpu",
            "output": {"dir": str(tmp_path / "out")},
            "tracking": {"enabled": False},
        },
    )
    result = run_simulate(cfg)
    (row,) = result.episodes
    assert row["steps"] == 3 and not row["error"], row
