# conla prepare on the synthetic sample, tiny frames, 2 CPU cores.
# First: conla generate-sample sample_data --corrupt 5
# Then:  conla prepare -c configs/local/prepare.yaml            (SSv2 layout)
#        conla prepare -c configs/local/prepare.yaml dataset.format=bridge dataset.root=sample_data/bridge output.dir=outputs/prepare-bridge
preset: debug
dataset:
  format: ssv2
  root: sample_data/ssv2/videos
  labels: sample_data/ssv2/labels.json
  annotations: sample_data/ssv2/train.json
  name: sample-ssv2
pairs:
  size: 64
  per_clip: 2
decode:
  clips_per_task: 2
labeling:
  min_class_count: 2
output:
  dir: outputs/prepare
ray:
  num_cpus: 2
