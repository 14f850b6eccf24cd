# The local stage-3 policy in closed loop on ManiSkill3's PickCube (the Panda ships inside the wheel:
# no asset download), on the CPU: SAPIEN's CPU physics, lavapipe rendering (make install fetches it),
# 64 px camera frames, a handful of seeded episodes on 2 Ray actors.
#   conla simulate -c configs/local/sim_pickcube.yaml [init.from=outputs/stage3/export]
# About 70 ms a step at 128 px on one core, ~8 s to make the env: 6 episodes of 50 steps take a minute
# or two. Results: outputs/simulate/pickcube/results.md; docs/simulation.md explains the numbers.
init:
  from: outputs/stage3/export
tasks:
  - env_id: PickCube-v1
    episodes: 6
    instruction: move the red cube to the green goal
env:
  sim_backend: cpu
  render_backend: cpu
  image_size: 64
  show_goal: true  # PickCube hides its goal from the camera; the instruction names it (docs/simulation.md)
  control_mode: pd_ee_delta_pose
actors:
  num_actors: 2
  cpus_per_actor: 1.0
seed: 0
videos: 2
device: cpu
ray:
  num_cpus: 2
output:
  dir: outputs/simulate/pickcube
