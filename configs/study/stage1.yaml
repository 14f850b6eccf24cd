# The learning study's stage-1 budget (docs/ablation.md), the `conla` variant; `preset=lapa`,
# `preset=action` or `preset=action_visual_noinv` select the others of Table 3 on the same budget.
#   conla prepare -c configs/study/prepare.yaml            (see that file for the data)
#   conla stage1  -c configs/study/stage1.yaml [preset=lapa] [data.seed=1]
# The debug LAM at 64 px, 6,000 steps of batch 16 (class-aware: 4 classes x 4 pairs), constant lr 3e-4,
# reconstruction only for the first 300 steps: the paper's 5,000 of 100,000 (5%) as the same fraction.
# Two input changes of ours for every variant (docs/ablation.md, "What stopped the reconstruction"):
# no LayerNorm over each input patch (patch_norm: false) and O_t's raw patch pixels in the decoder's
# queries (decoder_pixels: true).
# One Train worker on one core: the Table 3 and Table 4 sweeps run two trials side by side on 2 cores.
preset: conla
model:
  preset: debug
  patch_norm: false
  decoder_pixels: true
loss:
  warmup_steps: 300
optim:
  steps: 6000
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
  every: 2000
log:
  every: 200
  images_every: 2000
output:
  dir: outputs/study/stage1
ray:
  num_cpus: 2
