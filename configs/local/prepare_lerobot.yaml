# conla prepare on a LeRobot dataset (the v3.0 layout lerobot writes: meta/info.json, meta/episodes/,
# data/, videos/<camera>/ with AV1 videos): each episode is a clip, the frames of its camera's video
# between its from/to timestamps, with its task as the instruction and its 7-D actions.
# First: make lerobot-sample   (lerobot's own writer writes six short episodes into sample_data/lerobot)
# Then:  conla prepare -c configs/local/prepare_lerobot.yaml
# Your own: dataset.root=/data/lerobot/my_dataset dataset.camera=front (or observation.images.front;
# needed when the dataset has several cameras)
preset: debug
dataset:
  format: lerobot
  root: sample_data/lerobot
  name: sample-lerobot
pairs:
  size: 64
  per_clip: 4
decode:
  clips_per_task: 2
labeling:
  min_class_count: 1
output:
  dir: outputs/prepare-lerobot
ray:
  num_cpus: 2
