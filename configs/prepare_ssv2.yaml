# Full-size SSv2 preparation: 256 px frames (LAPA's size), frame interval 30 (the paper's
# LAM hyperparameter table, Appendix, for SSv2), the 174 templates as classes, and every valid start of each clip (pairs.per_clip: all): LAPA
# draws a fresh random start for every sample, and writing every start once is the offline form of that.
# A clip of n frames gives n - 30 pairs: SSv2 clips average about 45 frames at 12 fps, so ~15 pairs a
# clip (clips of 30 frames or fewer are rejected with the reason; pairs.short_clips=shrink keeps them).
#   ray job submit --working-dir . -- python jobs/prepare.py -c configs/prepare_ssv2.yaml dataset.root=/data/ssv2/videos
preset: paper
dataset:
  format: ssv2
  root: /data/ssv2/20bn-something-something-v2
  labels: /data/ssv2/labels/something-something-v2-labels.json
  annotations: /data/ssv2/labels/something-something-v2-train.json
pairs:
  size: 256
  per_clip: all
  frame_format: jpeg
decode:
  workers: 64
  clips_per_task: 16
output:
  dir: /data/conla/prepare/ssv2
