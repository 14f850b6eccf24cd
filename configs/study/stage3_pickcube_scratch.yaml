# Stage 3 from scratch on the 100 PickCube demonstrations, at Table 1's budget (the stage3: section of
# configs/study/table1_pickcube.yaml), alone: docs/simulation.md, "Why the language policies do not learn the task".
#   conla stage3 -c configs/study/stage3_pickcube_scratch.yaml [data.shift=4] [model.freeze_vision=false] output.dir=...
model:
  preset: debug
policy:
  decoding: autoregressive
actions:
  bins: 256
  method: quantile
optim:
  steps: 2000
  batch_size: 16
  lr: 0.001
  weight_decay: 0.0
data:
  val_fraction: 0.2
  seed: 0
  dir: outputs/prepare/sim_pickcube
  shift: 0
deepspeed:
  zero_stage: 3
scaling:
  num_workers: 2
  cpus_per_worker: 0.5
checkpoint:
  every: 1000
log:
  every: 100
init:
  from: null
output:
  dir: outputs/study/stage3-pickcube-scratch
ray:
  num_cpus: 2
