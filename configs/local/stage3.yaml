# Stage 3: finetune the stage-2 policy on robot actions (the prepared Bridge-layout sample), 256 quantile
# bins per dimension, binary gripper. init.from=null trains from scratch (the paper's SCRATCH baseline).
#   conla prepare -c configs/local/prepare.yaml dataset.format=bridge ... output.dir=outputs/prepare-bridge
#   conla stage3 -c configs/local/stage3.yaml
model:
  preset: debug
policy:
  decoding: autoregressive  # each action token fed back (kept from this config, not the stage-2 export)
init:
  from: outputs/stage2/export
actions:
  bins: 256
  method: quantile
optim:
  steps: 60
  batch_size: 16
  lr: 1.0e-3
  weight_decay: 0.0
data:
  dir: outputs/prepare-bridge
  val_fraction: 0.2
deepspeed:
  zero_stage: 3
scaling:
  num_workers: 2
  cpus_per_worker: 0.5
checkpoint:
  every: 30
log:
  every: 10
output:
  dir: outputs/stage3
ray:
  num_cpus: 2
