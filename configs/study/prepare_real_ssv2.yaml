# The 9 real SSv2 clips of ../shared/data (README there) at the study model's 64 px, for evaluating the
# study's stage-1 exports on real human video (docs/evaluate.md). The manifest real_ssv2.csv lists them
# relative to dataset.root with their SSv2 template as the class (5 Closing, 41 Moving away from the
# camera, 93 Pushing from left to right). Five clips are 427x240 at 12 fps (47-58 frames); task41/0 and
# task93/* are 1080p phone recordings at 30 fps (94-154 frames), where k = 30 spans 1 s instead of 2.5 s.
# task93/1 and task93/2 are byte-identical files, so the set holds 8 distinct clips.
#   conla prepare -c configs/study/prepare_real_ssv2.yaml
#   conla evaluate -c configs/local/evaluate.yaml init.from=<stage-1 export> data.dir=outputs/study/prepare-real-ssv2
preset: debug
dataset:
  format: manifest
  manifest: configs/study/real_ssv2.csv
  root: ../shared/data
  name: real-ssv2
pairs:
  size: 64
  per_clip: 8  # evenly spaced starts: every clip weighs the same (the 30 fps clips have 64-124 starts)
decode:
  workers: 1
  clips_per_task: 3
output:
  dir: outputs/study/prepare-real-ssv2
ray:
  num_cpus: 1
