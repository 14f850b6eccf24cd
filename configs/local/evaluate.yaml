# Latent action quality of the local stage-1 export on the prepared sample (report.md, metrics.json,
# PNGs in output.dir, one MLflow run):
#   conla prepare -c configs/local/prepare.yaml      (writes outputs/prepare)
#   conla stage1  -c configs/local/stage1.yaml       (writes outputs/stage1/export)
#   conla evaluate -c configs/local/evaluate.yaml
# Another export or dataset: init.from=outputs/lapa/export data.dir=outputs/prepare-bridge output.dir=...
data:
  dir: outputs/prepare
  max_pairs: 2000
  seed: 0
init:
  from: outputs/stage1/export
probes:
  test_fraction: 0.3
transplant:
  sources: 6
  targets: 8
device: cpu
output:
  dir: outputs/evaluate
