# Paper-scale stage 2 (latent action pretraining), LAPA's recipe: a 7B LLaVA-style policy
# (LLaVA-1.5-7B shape: Llama-2-7B + CLIP ViT-L/14-336 + MLP projector) from a local checkpoint
# folder, 8 H100, ZeRO-3, bf16, global batch 256, lr 2e-5, 70k steps; vision tower frozen.
#   conla plan-memory -c configs/stage2_7b.yaml        (per-GPU memory for 1-64 GPUs, no weights needed)
#   ray job submit --working-dir . -- python jobs/stage2.py -c configs/stage2_7b.yaml \
#       model.pretrained=/models/llava-1.5-7b-hf data.dir=/data/conla/latents/ssv2
model:
  preset: llava-7b
  pretrained: /models/llava-1.5-7b-hf
  freeze_vision: true
policy:
  decoding: autoregressive  # LAPA's: each latent token fed back; `parallel`: all 4 slots in one pass
optim:
  steps: 70000
  batch_size: 256
  micro_batch_size: 8
  lr: 2.0e-5
  weight_decay: 0.0
  betas: [0.9, 0.95]
  grad_clip: 1.0
  lr_warmup_steps: 1000
data:
  dir: /data/conla/latents/ssv2
  val_fraction: 0.01
deepspeed:
  zero_stage: 3
  offload_optimizer: false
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
  dir: /data/conla/runs/stage2_7b
