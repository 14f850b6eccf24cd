# conla prepare on a manifest: segments of the sample's long videos (each row one clip, start / end in
# seconds, as Ego4D or EPIC-Kitchens narrations give them), tiny frames, 2 CPU cores.
# First: conla generate-sample sample_data --corrupt 5
# Then:  conla prepare -c configs/local/prepare_manifest.yaml
# Your own videos: dataset.manifest=/data/clips.csv dataset.root=/data/videos (relative paths are
# resolved against root, default the manifest's folder); a manifest with its own column names:
#   dataset.columns.path=video_file dataset.columns.instruction=narration dataset.columns.start=start_sec
preset: debug
dataset:
  format: manifest
  manifest: sample_data/manifest/clips.csv
  segment_unit: seconds  # or frames (frame indices from 0); a clip is the frames of [start, end)
  name: sample-manifest
pairs:
  size: 64
  per_clip: 2
decode:
  clips_per_task: 2
labeling:
  min_class_count: 2
output:
  dir: outputs/prepare-manifest
ray:
  num_cpus: 2
