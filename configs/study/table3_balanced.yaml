# Table 3 on the hidden-cue data with the contrastive weights balanced against the reconstruction
# (docs/ablation.md, "Why the contrastive decoders ignore their latent"): the three contrastive variants
# of configs/study/table3_hidden.yaml, each preset's weights times loss.contrastive_scale=0.01, 3 seeds.
# `lapa` has no contrastive terms, so its rows are those of table3_hidden.
#   (data: see configs/study/prepare_hidden.yaml)
#   conla sweep -c configs/study/table3_balanced.yaml
base: configs/study/stage1.yaml
stage1:
  data:
    dir: outputs/study/prepare-train-hidden
  loss:
    contrastive_scale: 0.01
  log:
    images_every: 0
space:
  preset:
    grid: [action, action_visual_noinv, conla]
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
  dir: outputs/study/table3-balanced
tracking:
  run_name: sweep-table3-balanced
ray:
  num_cpus: 4
