# A 7B-shaped stage-3 (action finetuning) config of this project, not the paper's setup: the stage-2
# export finetuned on a BridgeData V2 prepare output, 256 quantile bins, ZeRO-3, bf16 on 8 GPUs; its
# steps (20k), batch (256) and warm-up (500) are this project's choice for a full Bridge finetuning set,
# from neither the paper nor LAPA. The recipe the paper follows (LAPA's SimplerEnv finetuning: 100
# trajectories, every timestep, 500 steps, batch 128, lr 2e-5) is configs/stage3_lapa_recipe.yaml.
# data.dir below is the stage-1 prepare (frame interval 5: the last 4 steps that have an action get no row);
# for every timestep prepare with pairs.interval=1 pairs.per_clip=all (configs/prepare_finetune.yaml).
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
