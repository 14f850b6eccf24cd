# The paper's Table 1 at laptop scale, in closed loop (docs/simulation.md): PickCube on the CPU, the
# goal marker shown, 24 seeded episodes per policy. Rows: a policy pretrained on `lapa` latents and one
# on `conla` latents (stage 2 on the learning study's human-video pairs, labeled by Table 3's seed-0
# stage-1 exports), the same stage 3 from scratch (SCRATCH), and a behaviour-cloning reference
# trained on the demonstrations alone. Every policy is finetuned on the same 100 demonstrations.
#   conla sweep -c configs/study/table3.yaml                   (the stage-1 exports; docs/ablation.md)
#   conla sim-demos -c configs/local/sim-demos_pickcube.yaml   (100 demonstrations, goal shown)
#   conla prepare -c configs/prepare_finetune.yaml dataset.root=outputs/sim_demos/pickcube/raw \
#       pairs.size=64 output.dir=outputs/prepare/sim_pickcube
#   conla table1 -c configs/study/table1_pickcube.yaml
# A rerun keeps the steps that finished (rerun=true redoes them).
stage1:
  lapa: outputs/study/table3/trials/trial-000/export   # preset lapa, data.seed 0
  conla: outputs/study/table3/trials/trial-009/export  # preset conla, data.seed 0
human_data: outputs/study/prepare-train
demos: outputs/prepare/sim_pickcube
scratch: true
stage2:
  model:
    preset: debug
  policy:
    decoding: autoregressive
  optim:
    steps: 2000
    batch_size: 16
    lr: 1.0e-3
    weight_decay: 0.0
  data:
    val_fraction: 0.1
  deepspeed:
    zero_stage: 3
  scaling:
    num_workers: 2
    cpus_per_worker: 0.5
  checkpoint:
    every: 1000
  log:
    every: 100
stage3:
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
    lr: 1.0e-3
    weight_decay: 0.0
  data:
    val_fraction: 0.2
    seed: 0
  deepspeed:
    zero_stage: 3
  scaling:
    num_workers: 2
    cpus_per_worker: 0.5
  checkpoint:
    every: 1000
  log:
    every: 100
bc:
  steps: 3000
  batch_size: 64
  lr: 1.0e-3
simulate:
  tasks:
    - env_id: PickCube-v1
      episodes: 24
      max_steps: 100  # the demonstrations take 40 to 70 steps; the task's own limit is 50
      instruction: move the red cube to the green goal
  env:
    sim_backend: cpu
    render_backend: cpu
    image_size: 64
    show_goal: true
    control_mode: pd_ee_delta_pose
  actors:
    num_actors: 2
    cpus_per_actor: 1.0
  seed: 0
  videos: 2
  device: cpu
output:
  dir: outputs/study/table1
ray:
  num_cpus: 2
