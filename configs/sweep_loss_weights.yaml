# Loss weights and temperature of the contrastive terms (Eq. 4, Eq. 6): a 3 x 3 grid of action/visual
# weights, each with a temperature drawn log-uniformly around the paper's 0.07; ASHA stops the trials
# whose reconstruction lags once the contrastive terms are on (after the 5k warm-up steps).
#   ray job submit --working-dir . -- python jobs/sweep.py -c configs/sweep_loss_weights.yaml \
#       stage1.data.dir=/data/conla/prepare/ssv2 output.dir=/data/conla/sweeps/loss_weights
# Shorter than the 100k-step paper run (30k steps a trial); raise stage1.optim.steps for the full budget.
base: configs/stage1_ssv2.yaml
stage1:
  optim:
    steps: 30000
  data:
    dir: /data/conla/prepare/ssv2
  checkpoint:
    every: 2500  # each checkpoint is a Tune report: ASHA decides at these steps
space:
  loss.action:
    grid: [0.25, 1.0, 4.0]
  loss.visual:
    grid: [0.25, 1.0, 4.0]
  loss.temperature:
    loguniform: [0.03, 0.3]
num_samples: 1
seed: 0
metric: loss/mse
mode: min
scheduler: asha
asha:
  grace_period: 10000  # past the 5k warm-up, so every trial is judged with its contrastive terms on
  reduction_factor: 3
max_concurrent_trials: null
trial_cpus: 1
output:
  dir: /data/conla/sweeps/loss_weights
