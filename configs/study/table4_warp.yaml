# The paper's Table 4 on the budget of configs/study/stage1_warp.yaml (docs/ablation.md, "Table 3 and
# Table 4 on the centred budget"): `lapa` and `conla` trained on nested 10 / 50 / 100 % subsets of the
# --hide-cues training clips (data.fraction: a hashed subset by clip id, so 10 % lies inside 50 %),
# the same steps at every fraction, 3 seeds each, evaluated on the held-out counterfactual clips.
#   (data: see configs/study/prepare_hidden.yaml)
#   conla sweep -c configs/study/table4_warp.yaml
# Two trials side by side, each one Train worker on one core (as configs/study/table3_warp.yaml).
base: configs/study/stage1_warp.yaml
stage1:
  data:
    dir: outputs/study/prepare-train-hidden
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
evaluate_data: outputs/study/prepare-heldout-hidden
output:
  dir: outputs/study/table4-warp
tracking:
  run_name: sweep-table4-warp
ray:
  num_cpus: 4
