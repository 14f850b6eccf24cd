# The 25 real BridgeData (v1) WidowX trajectories of ../shared/data/bridge/raw_sample (4 tasks, 10
# steps each, 64x64 JPEG, 7-D actions), camera images0, at the study model's 64 px: every start at the
# Bridge interval k = 5, i.e. 5 pairs per trajectory. The classes are the spaCy (verb, direction) labels
# of the 4 instructions; each pair carries the recorded action, for the action_from_codes probe.
#   conla prepare -c configs/study/prepare_real_bridge.yaml
#   conla evaluate -c configs/local/evaluate.yaml init.from=<stage-1 export> data.dir=outputs/study/prepare-real-bridge
preset: debug
dataset:
  format: bridge
  root: ../shared/data/bridge/raw_sample
  camera: images0
  name: real-bridge
pairs:
  size: 64
  per_clip: all
decode:
  workers: 1
  clips_per_task: 8
labeling:
  min_class_count: 2
output:
  dir: outputs/study/prepare-real-bridge
ray:
  num_cpus: 1
