# The local stage-3 policy over HTTP, on this machine only (127.0.0.1).
#   conla serve -c configs/local/serve.yaml
#   curl -s http://127.0.0.1:8000/act        # what is served
# Request format, limits and exposing it safely: docs/serve.md.
init:
  from: outputs/stage3/export
http:
  host: 127.0.0.1
  port: 8000
  route_prefix: /act
limits:
  max_request_bytes: 8388608
  max_image_side: 1024
  max_instruction_chars: 512
replicas:
  num_replicas: 1
  cpus_per_replica: 1.0
  use_gpu: false
ray:
  num_cpus: 2
log_level: INFO  # one access line per request; WARNING for quiet
