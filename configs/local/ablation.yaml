# The paper's Table 3 ablation on the prepared sample: the 4 stage-1 variants with the same budget and
# data (lapa, action, action_visual_noinv, conla), each with 3 seeds (12 trials), on 2 CPU cores.
#   conla generate-sample sample_data --corrupt 5                 (the training clips)
#   conla generate-sample heldout_data --seed 7                   (other clips, for the evaluation)
#   conla prepare -c configs/local/prepare.yaml                   (writes outputs/prepare)
#   conla prepare -c configs/local/prepare.yaml dataset.root=heldout_data/ssv2/videos \
#       dataset.labels=heldout_data/ssv2/labels.json dataset.annotations=heldout_data/ssv2/train.json \
#       output.dir=outputs/prepare-heldout
#   conla sweep   -c configs/local/ablation.yaml
# `preset` is swept like any key: each trial is `conla stage1 -c configs/local/stage1.yaml preset=<variant>
# data.seed=<seed>` with the stage1.* keys below (model.seed and data.sampler_seed follow data.seed),
# then `conla evaluate` on each export, on the held-out clips of `evaluate_data`: evaluation.md holds
# every trial, evaluation_summary.md each variant as mean ± std over its seeds (our metrics in place
# of SimplerEnv success). About 2 minutes a trial on 2 cores.
base: configs/local/stage1.yaml
stage1:
  loss:
    warmup_steps: 100
  optim:
    steps: 300
  data:
    dir: outputs/prepare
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
  data.seed:
    grid: [0, 1, 2]
seed_key: data.seed
metric: loss/mse
mode: min
max_concurrent_trials: 1
evaluate: true
evaluate_data: outputs/prepare-heldout
trial_cpus: 0.5
output:
  dir: outputs/ablation
ray:
  num_cpus: 2
