# The paper's Table 3 at laptop scale (docs/ablation.md): the four stage-1 variants on the budget of
# configs/study/stage1.yaml, 3 seeds each (data.seed; model.seed and data.sampler_seed follow it),
# evaluated on the held-out counterfactual clips; evaluation_summary.md holds mean +- std per variant.
#   (data: see configs/study/prepare.yaml)
#   conla sweep -c configs/study/table3.yaml
# Two trials side by side, each one Train worker on one core (4 logical CPUs: 2 x (0.5 trial driver +
# 1 worker) and 1 for Ray Data's reads).
base: configs/study/stage1.yaml
stage1:
  log:
    images_every: 0
space:
  preset:
    grid: [lapa, action, action_visual_noinv, conla]
  data.seed:
    grid: [0, 1, 2]
seed_key: data.seed
metric: loss/mse
mode: min
max_concurrent_trials: 2
trial_cpus: 0.5
evaluate: true
evaluate_data: outputs/study/prepare-heldout
output:
  dir: outputs/study/table3
ray:
  num_cpus: 4
