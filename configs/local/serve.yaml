# The local stage-3 policy over HTTP, on this machine only (127.0.0.1).
#   conla serve -c configs/local/serve.yaml
#   curl -s http://127.0.0.1:8000/act        # what is served; /act/docs: the request schema
# Request format, limits, the API key and exposing it safely: docs/serve.md.
init:
  from: outputs/stage3/export
http:
  host: 127.0.0.1  # any other host is refused unless an API key is set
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
  autoscaling: null  # or {min_replicas: 1, max_replicas: 2, target_ongoing_requests: 4} (num_replicas: 1)
batching:
  max_batch_size: 8  # concurrent requests predicted in one forward; 1: unbatched
  batch_wait_timeout_s: 0.005
ray:
  num_cpus: 2
log_level: INFO  # one access line per request; WARNING for quiet
# api_key: the env var CONLA_SERVE_API_KEY is the place for it (a key written here is masked in
# --print-config, but it is still a key in a file). Set, every request needs `Authorization: Bearer <key>`.
