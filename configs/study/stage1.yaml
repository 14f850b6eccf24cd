# The learning study's stage-1 budget (docs/ablation.md), the `conla` variant; `preset=lapa`,
# `preset=action` or `preset=action_visual_noinv` select the others of Table 3 on the same budget.
#   conla prepare -c configs/study/prepare.yaml            (see that file for the data)
#   conla stage1  -c configs/study/stage1.yaml [preset=lapa] [data.seed=1]
# The debug LAM at 64 px, 1,500 steps of batch 16 (class-aware: 4 classes x 4 pairs), constant lr 3e-4,
# reconstruction only for the first 75 steps: the paper's 5,000 of 100,000 (5%) as the same fraction.
# One Train worker on one core: the Table 3 and Table 4 sweeps run two trials side by side on 2 cores.
preset: conla
model:
  preset: debug
loss:
  warmup_steps: 75
optim:
  steps: 1500
  batch_size: 16
  lr: 3.0e-4
data:
  dir: outputs/study/prepare-train
  sampler: class_aware
  classes_per_batch: 4
  seed: 0
deepspeed:
  zero_stage: 2
scaling:
  num_workers: 1
  cpus_per_worker: 1
checkpoint:
  every: 500
log:
  every: 100
  images_every: 500
output:
  dir: outputs/study/stage1
ray:
  num_cpus: 2
