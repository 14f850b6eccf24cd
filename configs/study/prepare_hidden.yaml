# The learning study's data with hidden first-frame cues (docs/ablation.md, "Table 3 on scenes whose
# first frame does not tell the motion"): the same generator with --hide-cues (paths centred at random,
# sizes x0.7-1.6, half of the lateral hands pulling: 8 classes), 720 training clips and 40 held-out
# counterfactual groups drawn with another seed.
#   conla generate-sample outputs/study/sample-train-hidden --clips 720 --seed 11 --layout ssv2 --hide-cues
#   conla generate-sample outputs/study/sample-heldout-hidden --counterfactual 40 --seed 12 --hide-cues
#   conla prepare -c configs/study/prepare_hidden.yaml
#   conla prepare -c configs/study/prepare_hidden.yaml dataset.root=outputs/study/sample-heldout-hidden/ssv2/videos \
#     dataset.labels=outputs/study/sample-heldout-hidden/ssv2/labels.json \
#     dataset.annotations=outputs/study/sample-heldout-hidden/ssv2/train.json dataset.name=study-heldout-hidden \
#     output.dir=outputs/study/prepare-heldout-hidden
preset: debug
dataset:
  format: ssv2
  root: outputs/study/sample-train-hidden/ssv2/videos
  labels: outputs/study/sample-train-hidden/ssv2/labels.json
  annotations: outputs/study/sample-train-hidden/ssv2/train.json
  name: study-train-hidden
pairs:
  size: 64
  per_clip: 4
decode:
  clips_per_task: 8
labeling:
  min_class_count: 2
output:
  dir: outputs/study/prepare-train-hidden
ray:
  num_cpus: 2
