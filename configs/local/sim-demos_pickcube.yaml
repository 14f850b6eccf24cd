# 100 successful PickCube demonstrations from ManiSkill3's motion planner (the paper's "100 finetuning
# trajectories", for the local task), in the BridgeData V2 raw layout, then prepared for stage 3:
#   conla sim-demos -c configs/local/sim-demos_pickcube.yaml
#   conla prepare -c configs/prepare_finetune.yaml dataset.root=outputs/sim_demos/pickcube/raw \
#       pairs.size=64 output.dir=outputs/prepare/sim_pickcube
# The camera frames match configs/local/sim_pickcube.yaml (64 px, the same instruction), so a policy
# finetuned on these is evaluated on what it was trained on. Failed plans are refused and counted.
task:
  env_id: PickCube-v1
  instruction: move the red cube to the green goal
  max_steps: 100  # the task's own 50 is too few for the planned pick (about 40 to 70 steps)
env:
  sim_backend: cpu
  render_backend: cpu
  image_size: 64
  show_goal: true  # PickCube hides its goal from the camera; the instruction names it (docs/simulation.md)
demos: 100
max_attempts: 300
seed: 1000  # not the evaluation's seeds (configs/local/sim_pickcube.yaml: 0..)
output:
  dir: outputs/sim_demos/pickcube
