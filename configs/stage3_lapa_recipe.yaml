# Stage 3 (action finetuning) with the recipe the paper follows from LAPA for SimplerEnv ("Both the
# pretraining and finetuning stages follow the LAPA framework", Appendix; 100 finetuning trajectories,
# 25 successful rollouts per task). The numbers come from LAPA's public code, repo
# LatentActionPretraining/LAPA (scripts/, data/ and latent_pretraining/ at commit b22a3183, README.md at
# 00a94bfd):
#   - 500 steps:            scripts/finetune_simpler.sh  --total_steps=500
#   - batch 128, no accum:  scripts/finetune_simpler.sh  --train_dataset.json_delta_action_dataset.batch_size=128,
#                                                        --optimizer.accumulate_gradient_steps=1
#   - lr 2e-5, constant:    scripts/finetune_simpler.sh  --optimizer.adamw_optimizer.lr=2e-5, end_lr=2e-5,
#                           lr_warmup_steps=0 (start = end = 2e-5, so lr_decay_steps=100 changes nothing)
#   - weight decay 0:       scripts/finetune_simpler.sh  --optimizer.adamw_optimizer.weight_decay=0
#   - bf16, 4 devices:      scripts/finetune_simpler.sh  --dtype='bf16', --mesh_dim='!-1,4,1,1' (4-way FSDP;
#                           the README: its finetuning ran on "4 80GB-A100 GPUs")
#   - 7 action tokens:      scripts/finetune_simpler.sh  ...n_tokens_per_action=7
#   - one frame, no aug:    scripts/finetune_simpler.sh  ...max_n_frames=1, ...img_aug=False
#   - 256 quantile bins:    data/finetune_preprocess.py  pd.qcut(..., args.discretize_bins (default 256),
#                           duplicates='drop') per dimension 0-5 of the finetuning actions; gripper int(a[6]),
#                           bins [-0.5, 0.5, 1.5]. Dropped duplicate edges leave 243-244 bins per dimension
#                           in LAPA's data/simpler.csv (hence --llama.action_vocab_size=245 in the script).
#   - every timestep:       README "Fine-tuning LAPA": one JSON row per step ("episode_0/step_0", image,
#                           raw_actions); the finetuning set here is configs/prepare_finetune.yaml
#                           (pairs.interval=1, pairs.per_clip=all: every step that has an action).
#   - 100 trajectories:     README "For fine-tuning on SIMPLER rollout trajectories (100 trajecories)";
#                           the ConLA paper's Appendix: 25 per task. No config key: it is the data folder.
# 500 steps x 128 = 64,000 samples, many epochs of 100 short trajectories.
# What this config cannot reproduce (no key, or a different model): LAPA's policy is LWM-7B (JAX) on 256
# VQGAN tokens of a 256x256 frame (latent_pretraining/data.py n_tokens_per_frame=256, seq_length=384);
# here it is the LLaVA-1.5-7B shape with its CLIP tower at 336 px, frames upsampled from the prepared
# 256 px. LAPA's gripper is truncated (int), here thresholded at actions.gripper_threshold (same for
# 0/1 grippers). AdamW betas and gradient clipping are not set by LAPA's script (its optimizer
# library's defaults apply, outside the LAPA repo); the values below are this project's stage-2 ones.
# LAPA's prompt (data/finetune_preprocess.py: "<s> You are a helpful assistant. USER: {instruction}
# ASSISTANT:") is not set: model.prompt stays the default that stage 2 trained with.
# Vision tower frozen, language model trained: the paper's Sec. 3.3 ("Action Finetuning").
# A 7B policy at micro-batch 8 x 4 GPUs with 4 accumulation steps is the same global batch of 128.
#   conla prepare -c configs/prepare_finetune.yaml dataset.root=/data/simpler_rollouts/raw
#   ray job submit --working-dir . -- python jobs/stage3.py -c configs/stage3_lapa_recipe.yaml \
#       init.from=/data/conla/runs/stage2_7b/export data.dir=/data/conla/prepare/finetune
# init.from=null gives the paper's SCRATCH baseline (the pretrained VLM without latent pretraining).
model:
  preset: llava-7b
  pretrained: /models/llava-1.5-7b-hf
  freeze_vision: true
init:
  from: /data/conla/runs/stage2_7b/export
actions:
  bins: 256
  method: quantile
  gripper_threshold: 0.5
optim:
  steps: 500
  batch_size: 128
  micro_batch_size: 8
  lr: 2.0e-5
  lr_warmup_steps: 0
  weight_decay: 0.0
  betas: [0.9, 0.95]
  grad_clip: 1.0
data:
  dir: /data/conla/prepare/finetune
  val_fraction: 0.0  # LAPA holds nothing out (--eval_steps=0); the score is SimplerEnv success
deepspeed:
  zero_stage: 3
  precision: bf16
scaling:
  num_workers: 4
  use_gpu: true
  cpus_per_worker: 8
checkpoint:
  every: 500  # LAPA saves once, at the end (--save_milestone_freq=500)
  keep: 1
  max_failures: 3
log:
  every: 1  # LAPA logs every step (--log_freq=1)
eval:
  max_rows: 512  # token accuracy / action L1 on the training rows (no held-out clips)
output:
  dir: /data/conla/runs/stage3_lapa_recipe
