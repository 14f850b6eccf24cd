# The stage-3 policy served by a KubeRay RayService (KubeRay operator >= 1.6, Ray 2.61.0, API ray.io/v1):
# Ray Serve with the builder conla.serve:app, the same FastAPI app, batching and checks as
# `conla serve`, one GPU replica per pod, autoscaled between 1 and 4 replicas (the Ray autoscaler adds
# the pods). docs/serve.md has the request format; docs/cluster.md the image and storage.
#   kubectl apply -f cluster/kuberay/rayservice.yaml
#   kubectl get rayservice conla-policy -w                 # Ready once the app is RUNNING
#   kubectl port-forward svc/conla-policy-serve-svc 8000   # then, from this machine:
#   curl -s http://127.0.0.1:8000/act -H "Authorization: Bearer $CONLA_SERVE_API_KEY"
# Serves init_from below (an export of `conla stage3` on the PVC; every pod mounts it at /data).
# Needs, besides the image, PVC `conla-data` and Secret `conla-ray-auth` described in raycluster.yaml:
#   - Secret `conla-serve-api-key` with key `api_key`: the key every request must send as
#     `Authorization: Bearer <key>`. Serve's proxies listen on 0.0.0.0 here (the Service reaches them
#     on the pod network), and the builder refuses to start without a key:
#       kubectl create secret generic conla-serve-api-key --from-literal=api_key="$(openssl rand -hex 32)"
# The Service is ClusterIP: put an Ingress with TLS in front to reach it from outside the cluster (the
# key travels in a header, unencrypted over plain HTTP).
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: conla-policy
  labels:
    app.kubernetes.io/name: conla
    conla/stage: serve
spec:
  # Ray Serve's own config (configs/serve/policy.yaml is the local twin); `args` are `conla serve` keys.
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
    applications:
      - name: conla-policy
        route_prefix: /act
        import_path: conla.serve:app
        args:
          init_from: /data/conla/runs/stage3_7b/export
          http:
            host: 0.0.0.0          # as http_options: refused unless CONLA_SERVE_API_KEY is set
          limits:
            max_request_bytes: 8388608
            max_image_side: 1024
            max_instruction_chars: 512
          batching:
            max_batch_size: 8
            batch_wait_timeout_s: 0.01
          replicas:
            cpus_per_replica: 4.0
            use_gpu: true
            autoscaling:
              min_replicas: 1
              max_replicas: 4
              target_ongoing_requests: 8
          log_level: INFO
  rayClusterConfig:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
      secretName: conla-ray-auth          # KubeRay >= 1.6; with 1.5.x drop it (the operator generates one)
    enableInTreeAutoscaling: true
    autoscalerOptions:
      idleTimeoutSeconds: 600
    headGroupSpec:
      rayStartParams:
        # dashboard-host exception: 0.0.0.0, not 127.0.0.1. The KubeRay operator deploys serveConfigV2
        # and polls the app's health through the dashboard's REST API over the head Service (port
        # 8265), which needs the dashboard on the pod network. Token auth stays on; the Service is
        # ClusterIP only; limit who may reach port 8265 with a NetworkPolicy (docs/cluster.md).
        dashboard-host: "0.0.0.0"
        num-cpus: "0"                       # the Serve controller and a proxy; no replicas
      template:
        spec:
          containers:
            - name: ray-head
              image: registry.example.com/conla-ray:0.1.0
              imagePullPolicy: IfNotPresent
              env:
                # The builder runs here (it checks the key before any replica starts) and passes it on.
                - name: CONLA_SERVE_API_KEY
                  valueFrom:
                    secretKeyRef: {name: conla-serve-api-key, key: api_key}
                - {name: HF_HUB_OFFLINE, value: "1"}
                - {name: TRANSFORMERS_OFFLINE, value: "1"}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8000, name: serve}
              resources:
                limits: {cpu: "4", memory: 16Gi}
                requests: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: conla-data}
    workerGroupSpecs:
      # One replica of the 7B policy per pod: 1 GPU with room for the export's weights (loaded in the
      # dtype they were saved in: fp32 from `conla stage3`, about 28 GB, so a 40-48 GB GPU), 4 CPUs for
      # the replica and the rest for the pod's Serve proxy.
      - groupName: gpu-serve
        replicas: 1
        minReplicas: 1
        maxReplicas: 4
        rayStartParams: {}
        template:
          spec:
            # nodeSelector: {node.kubernetes.io/instance-type: g6e.2xlarge}   # 1 x L40S 48 GB
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
            containers:
              - name: ray-worker
                image: registry.example.com/conla-ray:0.1.0
                imagePullPolicy: IfNotPresent
                env:
                  - name: CONLA_SERVE_API_KEY
                    valueFrom:
                      secretKeyRef: {name: conla-serve-api-key, key: api_key}
                  - {name: HF_HUB_OFFLINE, value: "1"}
                  - {name: TRANSFORMERS_OFFLINE, value: "1"}
                ports:
                  - {containerPort: 8000, name: serve}
                resources:
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                  requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: data, mountPath: /data}
            volumes:
              - name: data
                persistentVolumeClaim: {claimName: conla-data}
