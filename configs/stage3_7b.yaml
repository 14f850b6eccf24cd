# Paper-scale stage 3 (action finetuning) of the 7B policy on BridgeData V2 (raw layout, prepared with
# `conla prepare -c configs/prepare_bridge.yaml`): the stage-2 export, 256 quantile bins, ZeRO-3, bf16.
# init.from=null gives the paper's SCRATCH baseline (the pretrained VLM without latent pretraining).
#   ray job submit --working-dir . -- python jobs/stage3.py -c configs/stage3_7b.yaml \
#       init.from=/data/conla/runs/stage2_7b/export data.dir=/data/conla/prepare/bridge
model:
  preset: llava-7b
  pretrained: /models/llava-1.5-7b-hf
init:
  from: /data/conla/runs/stage2_7b/export
actions:
  bins: 256
  method: quantile
optim:
  steps: 20000
  batch_size: 256
  micro_batch_size: 8
  lr: 2.0e-5
  weight_decay: 0.0
  betas: [0.9, 0.95]
  lr_warmup_steps: 500
data:
  dir: /data/conla/prepare/bridge
  val_fraction: 0.05
deepspeed:
  zero_stage: 3
  precision: bf16
scaling:
  num_workers: 8
  use_gpu: true
  cpus_per_worker: 8
checkpoint:
  every: 2000
  keep: 3
  max_failures: 3
log:
  every: 20
eval:
  max_rows: 512  # on the driver's GPU when it has one, else CPU (slow for a 7B)
output:
  dir: /data/conla/runs/stage3_7b
