# The learning study's stage-1 budget with a decoder that moves pixels (docs/ablation.md, "A decoder that
# moves pixels"), the `conla` variant; `preset=lapa`, `preset=action` or `preset=action_visual_noinv`
# select the others on the same budget. The budget of configs/study/stage1.yaml (the debug LAM at 64 px,
# 6,000 steps of batch 16, class-aware batches, constant lr 3e-4, reconstruction only for the first
# 300 steps, no patch LayerNorm, O_t's raw pixels in the decoder's queries), on the hidden-cue data,
# with six changes measured there:
# - loss.contrastive_scale 0.01: both contrastive weights x0.01 (at 1 they collapse Z_a when they start);
# - loss.center: both contrastive losses on the embeddings minus their batch mean, so that Z_a cannot
#   collapse to one point when they start at step 300 (docs/ablation.md, "Why Z_a collapses at the switch-on");
# - model.patch_size 8: 8 px patches, an 8x8 grid (the decoder's per-patch head draws 192 pixels, not 768);
# - model.residual: the decoder predicts the change added to O_t;
# - model.warp (warp_reach 4 px): O_t resampled at predicted offsets, so a move is a move of pixels;
# - model.light: the scene-wide light change reaches the prediction through 3 numbers, not the codes.
#   conla prepare -c configs/study/prepare_hidden.yaml   (see that file for the data)
#   conla stage1  -c configs/study/stage1_warp.yaml [preset=lapa] [data.seed=1]
preset: conla
model:
  preset: debug
  patch_norm: false
  decoder_pixels: true
  patch_size: 8
  residual: true
  warp: true
  warp_reach: 4.0
  light: true
loss:
  warmup_steps: 300
  contrastive_scale: 0.01
  center: true
optim:
  steps: 6000
  batch_size: 16
  lr: 3.0e-4
data:
  dir: outputs/study/prepare-train-hidden
  sampler: class_aware
  classes_per_batch: 4
  seed: 0
deepspeed:
  zero_stage: 2
scaling:
  num_workers: 1
  cpus_per_worker: 1
checkpoint:
  every: 2000
log:
  every: 200
  images_every: 0
output:
  dir: outputs/study/stage1-warp
ray:
  num_cpus: 2
