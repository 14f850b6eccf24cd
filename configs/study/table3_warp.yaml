# Table 3 with the decoder that moves pixels (docs/ablation.md, "A decoder that moves pixels"): the four
# stage-1 variants on the budget of configs/study/stage1_warp.yaml, 3 seeds each, trained on the
# --hide-cues sample and evaluated on its held-out counterfactual clips; evaluation_summary.md holds
# mean +- std per variant.
#   (data: see configs/study/prepare_hidden.yaml)
#   conla sweep -c configs/study/table3_warp.yaml
# Two trials side by side, each one Train worker on one core (as configs/study/table3.yaml).
base: configs/study/stage1_warp.yaml
stage1:
  data:
    dir: outputs/study/prepare-train-hidden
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
evaluate_data: outputs/study/prepare-heldout-hidden
output:
  dir: outputs/study/table3-warp
tracking:
  run_name: sweep-table3-warp
ray:
  num_cpus: 4
