# The stage-3 policy as a Ray Serve config (Serve's own format, for `serve deploy` and `serve run`):
#   RAY_AUTH_MODE=token serve deploy configs/serve/policy.yaml --address http://127.0.0.1:8265
#   serve run configs/serve/policy.yaml                  # or start a local cluster and serve it here
#   serve status                                         # the app's and replicas' state
# `args` are the `conla serve` config's keys (configs/local/serve.yaml; `init_from` is init.from), read
# by the builder conla.serve:app. The host, port and route prefix are Serve's: http_options and
# route_prefix below. The export path is the cluster's: every node that can hold a replica must see it.
# A host other than 127.0.0.1 needs the API key: CONLA_SERVE_API_KEY in the nodes' environment
# (cluster/kuberay/rayservice.yaml takes it from a Secret); never write the key in this file.
proxy_location: EveryNode
http_options:
  host: 127.0.0.1
  port: 8000
applications:
  - name: conla-policy
    route_prefix: /act
    import_path: conla.serve:app
    args:
      init_from: /data/runs/bridge/stage3/export
      limits:
        max_request_bytes: 8388608
        max_image_side: 1024
        max_instruction_chars: 512
      batching:
        max_batch_size: 8
        batch_wait_timeout_s: 0.005
      replicas:
        cpus_per_replica: 1.0
        use_gpu: false
        autoscaling:
          min_replicas: 1
          max_replicas: 2
          target_ongoing_requests: 4
      log_level: INFO
