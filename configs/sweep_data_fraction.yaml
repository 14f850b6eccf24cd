# The data-scaling study (the paper's Table 4): stage 1 on 10%, 50% and 100% of the SSv2 pairs, as the
# `lapa` variant (this project's re-implementation of LAPA's latent action model: no split, no
# contrastive losses, NSVQ) and as full ConLA, each with 3 seeds: 18 full-size trials. The paper scores
# each by SimplerEnv success after stages 2 and 3; this sweep runs stage 1 and evaluates every export
# (`conla evaluate`) on held-out clips of the SSv2 validation split, then reports each (variant,
# fraction) as mean ± std over its seeds (evaluation_summary.md).
#   conla prepare -c configs/prepare_ssv2.yaml                     (the 100% folder, once)
#   ray job submit --working-dir . -- python jobs/prepare.py -c configs/prepare_ssv2.yaml \
#       dataset.annotations=/data/ssv2/labels/something-something-v2-validation.json \
#       dataset.fraction=0.1 output.dir=/data/conla/prepare/ssv2_validation   (the held-out clips, once)
#   ray job submit --working-dir . -- python jobs/sweep.py -c configs/sweep_data_fraction.yaml \
#       stage1.data.dir=/data/conla/prepare/ssv2 output.dir=/data/conla/sweeps/data_fraction
# The 10% and 50% subsets are cut from data.dir by the hash `conla prepare dataset.fraction=f` uses
# (no second decode): <output.dir>/data/<name>-fraction-0.1, -0.5. Every trial keeps the same budget
# (steps, batch): a scheduler would stop the small-data trials early, so there is none. The seeds
# change the model's initialisation and the batch order (model.seed and data.sampler_seed follow
# data.seed), not which clips a fraction holds: the subsets stay nested.
base: configs/stage1_ssv2.yaml
stage1:
  data:
    dir: /data/conla/prepare/ssv2
  checkpoint:
    every: 5000  # also each trial's Tune report
space:
  preset:
    grid: [lapa, conla]
  data.fraction:
    grid: [0.1, 0.5, 1.0]
  data.seed:
    grid: [0, 1, 2]
seed_key: data.seed
evaluate: true
evaluate_data: /data/conla/prepare/ssv2_validation
metric: loss/mse
mode: min
scheduler: none
max_concurrent_trials: null  # as many 8-GPU trials as the cluster holds (1 on 8 GPUs, 3 on 24)
trial_cpus: 1
output:
  dir: /data/conla/sweeps/data_fraction
