# A tiny sweep on 2 CPU cores: 2 trials of the debug LAM, 20 steps each, on the prepared sample.
#   conla prepare -c configs/local/prepare.yaml            (writes outputs/prepare)
#   conla sweep   -c configs/local/sweep.yaml
# Each trial is `conla stage1 -c configs/local/stage1.yaml` plus the stage1.* keys below plus its swept
# values; expect ~30 s a trial, most of it the start of the trial's Train worker group.
base: configs/local/stage1.yaml
stage1:
  loss:
    warmup_steps: 10  # the contrastive terms (and so the temperature) act from step 10
  optim:
    steps: 20
  data:
    dir: outputs/prepare
  scaling:
    cpus_per_worker: 0.25  # see trial_cpus below
  checkpoint:
    every: 10  # a checkpoint is a Tune report: two reports a trial
  log:
    every: 5
    images_every: 0
space:
  loss.temperature:
    grid: [0.07, 0.2]
metric: loss/mse
mode: min
scheduler: none
# On 2 CPUs: a trial's driver (0.5) + 2 workers (0.25 each) leave 1 CPU for the Ray Data tasks that
# read the pairs (each needs a whole CPU: with less free, the trial waits for data forever).
max_concurrent_trials: 1
trial_cpus: 0.5
output:
  dir: outputs/sweep
ray:
  num_cpus: 2
