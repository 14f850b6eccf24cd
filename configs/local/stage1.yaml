# Stage 1 on the prepared sample, debug model, 2 CPU workers with DeepSpeed ZeRO-2.
#   conla prepare -c configs/local/prepare.yaml            (writes outputs/prepare)
#   conla stage1  -c configs/local/stage1.yaml
# Ablation variants of the paper's Table 3: preset=lapa | action | action_visual_noinv | conla
preset: conla
model:
  preset: debug
loss:
  warmup_steps: 100
optim:
  steps: 300
  batch_size: 16
  lr: 3.0e-4
data:
  dir: outputs/prepare
  sampler: class_aware
  classes_per_batch: 4
deepspeed:
  zero_stage: 2
scaling:
  num_workers: 2
  cpus_per_worker: 0.5
checkpoint:
  every: 100
log:
  every: 10
  images_every: 100
output:
  dir: outputs/stage1
ray:
  num_cpus: 2
