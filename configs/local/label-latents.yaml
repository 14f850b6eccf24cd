# Latent labeling of the prepared sample with the local stage-1 export.
#   conla label-latents -c configs/local/label-latents.yaml
data:
  dir: outputs/prepare
init:
  from: outputs/stage1/export
inference:
  batch_size: 32
  workers: 2
  cpus_per_worker: 0.5
output:
  dir: outputs/latents
ray:
  num_cpus: 2
