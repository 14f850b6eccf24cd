# Paper-scale SSv2 preparation (LAPA / ConLA: 256 px frames, frame interval 30).
#   ray job submit --working-dir . -- python jobs/prepare.py -c configs/prepare_ssv2.yaml dataset.root=/data/ssv2/videos
preset: paper
dataset:
  format: ssv2
  root: /data/ssv2/20bn-something-something-v2
  labels: /data/ssv2/labels/something-something-v2-labels.json
  annotations: /data/ssv2/labels/something-something-v2-train.json
pairs:
  size: 256
  per_clip: 4
  frame_format: jpeg
decode:
  workers: 64
  clips_per_task: 16
output:
  dir: /data/conla/prepare/ssv2
