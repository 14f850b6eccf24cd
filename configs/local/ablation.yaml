# The paper's Table 3 ablation on the prepared sample: the 4 stage-1 variants with the same budget,
# data and seed (lapa, action, action_visual_noinv, conla), one trial each, on 2 CPU cores.
#   conla prepare -c configs/local/prepare.yaml            (writes outputs/prepare)
#   conla sweep   -c configs/local/ablation.yaml
# `preset` is swept like any key: each trial is `conla stage1 -c configs/local/stage1.yaml preset=<variant>`
# with the stage1.* keys below. About 1 minute a trial.
base: configs/local/stage1.yaml
stage1:
  loss:
    warmup_steps: 20
  optim:
    steps: 60
  data:
    dir: outputs/prepare
    seed: 0
  scaling:
    cpus_per_worker: 0.25  # trial driver 0.5 + 2 workers x 0.25 leave 1 CPU of 2 for Ray Data
  checkpoint:
    every: 30
  log:
    every: 10
    images_every: 0
space:
  preset:
    grid: [lapa, action, action_visual_noinv, conla]
metric: loss/mse
mode: min
max_concurrent_trials: 1
trial_cpus: 0.5
output:
  dir: outputs/ablation
ray:
  num_cpus: 2
