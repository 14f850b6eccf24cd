# The residual decoder (model.residual: predict O_{t+k} - O_t, added to O_t; docs/ablation.md) on the
# study's budget, for `lapa` and `conla`, 3 seeds each; compare with their rows of configs/study/table3.yaml.
#   (data: see configs/study/prepare.yaml)
#   conla sweep -c configs/study/residual.yaml
base: configs/study/stage1.yaml
stage1:
  model:
    residual: true
  log:
    images_every: 0
space:
  preset:
    grid: [lapa, conla]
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
  dir: outputs/study/residual
ray:
  num_cpus: 4
