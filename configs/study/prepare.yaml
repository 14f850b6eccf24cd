# The learning study's data (docs/ablation.md): synthetic human video with moving distractors, 720
# training clips and 60 held-out clips drawn with another seed (other scenes, objects and motions).
#   conla generate-sample outputs/study/sample-train --clips 720 --seed 11 --layout ssv2
#   conla generate-sample outputs/study/sample-heldout --counterfactual 40 --seed 12
#   conla prepare -c configs/study/prepare.yaml
#   conla prepare -c configs/study/prepare.yaml dataset.root=outputs/study/sample-heldout/ssv2/videos \
#     dataset.labels=outputs/study/sample-heldout/ssv2/labels.json \
#     dataset.annotations=outputs/study/sample-heldout/ssv2/train.json dataset.name=study-heldout \
#     output.dir=outputs/study/prepare-heldout
preset: debug
dataset:
  format: ssv2
  root: outputs/study/sample-train/ssv2/videos
  labels: outputs/study/sample-train/ssv2/labels.json
  annotations: outputs/study/sample-train/ssv2/train.json
  name: study-train
pairs:
  size: 64
  per_clip: 4
decode:
  clips_per_task: 8
labeling:
  min_class_count: 2
output:
  dir: outputs/study/prepare-train
ray:
  num_cpus: 2
