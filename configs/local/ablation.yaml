# The paper's Table 3 ablation on the prepared sample: the 4 stage-1 variants with the same budget,
# data and seed (lapa, action, action_visual_noinv, conla), one trial each, on 2 CPU cores.
#   conla prepare -c configs/local/prepare.yaml            (writes outputs/prepare)
#   conla sweep   -c configs/local/ablation.yaml
# `preset` is swept like any key: each trial is `conla stage1 -c configs/local/stage1.yaml preset=<variant>`
# with the stage1.* keys below, then `conla evaluate` on each export: evaluation.md holds the variants
# side by side (our metrics in place of SimplerEnv success). About 2 minutes a trial on 2 cores.
base: configs/local/stage1.yaml
stage1:
  loss:
    warmup_steps: 100
  optim:
    steps: 300
  data:
    dir: outputs/prepare
    seed: 0
  scaling:
    cpus_per_worker: 0.25  # trial driver 0.5 + 2 workers x 0.25 leave 1 CPU of 2 for Ray Data
  checkpoint:
    every: 100
  log:
    every: 10
    images_every: 0
space:
  preset:
    grid: [lapa, action, action_visual_noinv, conla]
metric: loss/mse
mode: min
max_concurrent_trials: 1
evaluate: true
trial_cpus: 0.5
output:
  dir: outputs/ablation
ray:
  num_cpus: 2
