# Stage 2 on the local latent labels: the debug policy (a tiny random LLaVA), 2 CPU workers, ZeRO-3.
#   conla label-latents -c configs/local/label-latents.yaml     (writes outputs/latents)
#   conla stage2 -c configs/local/stage2.yaml
model:
  preset: debug
policy:
  decoding: autoregressive  # LAPA's: each latent token fed back; `parallel`: all 4 slots in one pass
optim:
  steps: 60
  batch_size: 16
  lr: 1.0e-3
  weight_decay: 0.0
data:
  dir: outputs/latents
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
  dir: outputs/stage2
ray:
  num_cpus: 2
