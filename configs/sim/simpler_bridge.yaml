# The paper's SimplerEnv protocol ("WidowX + Bridge", Table 1): the four Bridge tasks of ManiSkill3's
# SimplerEnv port, 24 seeded episodes each, on a GPU cluster. Needs the asset pack bridge_v2_real2sim
# (scenes, objects, the real-to-sim overlay images) and widowx250s (the robot), fetched once:
#   python -m mani_skill.utils.download_asset bridge_v2_real2sim widowx250s -y     (MS_ASSET_DIR: where)
# Without them, `conla simulate` stops before any work and says so (it never reaches ManiSkill's
# download prompt).
#   ray job submit --working-dir . -- python jobs/simulate.py -c configs/sim/simpler_bridge.yaml \
#       init.from=/data/conla/stage3/bridge/export
# The WidowX's arm controller takes unnormalised end-effector deltas (metres, radians): the policy's
# 7-D Bridge action goes to it as it is (docs/simulation.md); each task's instruction is its own.
init:
  from: /data/conla/stage3/bridge/export
tasks:
  - env_id: PutSpoonOnTableClothInScene-v1
    episodes: 24
  - env_id: PutCarrotOnPlateInScene-v1
    episodes: 24
  - env_id: StackGreenCubeOnYellowCubeBakedTexInScene-v1
    episodes: 24
  - env_id: PutEggplantInBasketScene-v1
    episodes: 24
env:
  sim_backend: gpu
  render_backend: gpu
  image_size: 256  # LAPA's finetuning images are 256x256; the 3rd-view camera's own size is 640x480
  camera: 3rd_view_camera
  control_mode: arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos
actors:
  num_actors: 8
  cpus_per_actor: 2.0
  gpus_per_actor: 0.5  # two actors (env + 7B policy in bf16, ~15 GB) per 80 GB GPU
seed: 0
videos: 4
device: cuda
output:
  dir: /data/conla/simulate/simpler_bridge
