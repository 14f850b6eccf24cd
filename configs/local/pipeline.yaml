# The local pipeline: synthetic sample data -> prepare (SSv2 + Bridge layouts) -> stage 1 -> its quality
# report (evaluate) -> latent labels
# -> stage 2 -> stage 3 (latent-pretrained and from scratch). Needs no data; stage 3 uses the real Bridge
# sample when ../shared/data/bridge/raw_sample exists, else the sample's Bridge layout.
#   conla pipeline -c configs/local/pipeline.yaml
output:
  dir: outputs/pipeline
sample:
  clips: 24
  seed: 0
  corrupt: 5
datasets: [ssv2, bridge]
pairs:
  size: 64
  per_clip: 2
decode:
  clips_per_task: 2
labeling:
  min_class_count: 2
ray:
  num_cpus: 2
# Stage 1: the debug LAM on the prepared SSv2-layout sample, as the full ConLA variant
# (stage1_variant: lapa | action | action_visual_noinv | conla).
stages: [prepare, stage1, evaluate, label-latents, stage2, stage3]
stage1_data: ssv2
stage1_variant: conla
stage1:
  model:
    preset: debug
  loss:
    warmup_steps: 100
  optim:
    steps: 300
    batch_size: 16
    lr: 3.0e-4
  data:
    sampler: class_aware
    classes_per_batch: 4
  scaling:
    num_workers: 2
    cpus_per_worker: 0.5
  checkpoint:
    every: 100
  log:
    every: 10
    print_every: 50  # a progress line (with rate and ETA) every 50 steps when not on a terminal
    images_every: 100
# Stage 2: the debug policy (a tiny random LLaVA) on the latent labels; stage 3: on robot actions.
stage2:
  optim:
    steps: 60
    batch_size: 16
    lr: 1.0e-3
  scaling:
    num_workers: 2
    cpus_per_worker: 0.5
  log:
    print_every: 50
stage3:
  optim:
    steps: 300
    batch_size: 16
    lr: 1.0e-3
  scaling:
    num_workers: 2
    cpus_per_worker: 0.5
  log:
    print_every: 50
real_bridge:
  dir: ../shared/data/bridge/raw_sample
compare_scratch: true
