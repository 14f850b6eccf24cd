# Full-size stage 1 on SSv2. From the paper's LAM hyperparameter table (Appendix; LAPA's latent action
# quantizer sizes): AdamW, lr 1e-4, global batch 96, 100k steps, 5k warm-up steps of reconstruction only.
# This project's choices, not the paper's: 8 GPUs under ZeRO-2 (12 pairs each) and class-aware batches
# (4 classes a micro-batch, so the supervised contrastive loss has positives; the paper does not say
# how it batches).
#   ray job submit --working-dir . -- python jobs/stage1.py -c configs/stage1_ssv2.yaml data.dir=/data/conla/prepare/ssv2
preset: conla
model:
  preset: paper
loss:
  warmup_steps: 5000
optim:
  steps: 100000
  batch_size: 96
  lr: 1.0e-4
data:
  dir: /data/conla/prepare/ssv2
  sampler: class_aware
  classes_per_batch: 4
deepspeed:
  zero_stage: 2
  precision: auto
scaling:
  num_workers: 8
  use_gpu: true
  cpus_per_worker: 8
checkpoint:
  every: 2000
  keep: 3
  max_failures: 3
log:
  every: 50
  images_every: 2000
output:
  dir: /data/conla/stage1/ssv2
