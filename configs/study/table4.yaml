# The paper's Table 4 at laptop scale (docs/ablation.md): `lapa` and `conla` trained on nested 10 / 50 /
# 100 % subsets of the training clips (data.fraction: a hashed subset by clip id, so 10 % lies inside
# 50 %), same budget and steps as configs/study/stage1.yaml, 3 seeds each, evaluated on the held-out
# counterfactual clips.
#   (data: see configs/study/prepare.yaml)
#   conla sweep -c configs/study/table4.yaml
base: configs/study/stage1.yaml
stage1:
  log:
    images_every: 0
space:
  preset:
    grid: [lapa, conla]
  data.fraction:
    grid: [0.1, 0.5, 1.0]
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
  dir: outputs/study/table4
ray:
  num_cpus: 4
