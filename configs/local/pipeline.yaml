# The local pipeline: synthetic sample data -> prepare (SSv2 + Bridge layouts). Needs no data.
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
