# A long-running conla RayCluster on Kubernetes (KubeRay operator >= 1.6, Ray 2.61.0, API ray.io/v1):
# you submit jobs to it yourself with `ray job submit` through `kubectl port-forward`
# (docs/cluster.md). For one job per cluster, created and deleted by the operator, use the RayJobs
# next to this file instead.
#
# Needs, in the same namespace (none of them is in this file, and none may be):
#   - the image built from cluster/Dockerfile (replace registry.example.com/conla-ray:0.1.0);
#   - PersistentVolumeClaim `conla-data` (ReadWriteMany: EFS, FSx for Lustre, Filestore, NFS) with the
#     inputs, the outputs and the model folders; it is mounted at /data on every pod;
#   - Secret `conla-ray-auth` with key `auth_token` (the Ray token; see docs/cluster.md):
#       kubectl create secret generic conla-ray-auth --from-literal=auth_token="$(openssl rand -hex 32)"
#   - ConfigMap `conla-mlflow` with key `tracking_uri` (e.g. http://mlflow.mlflow.svc:5000);
#   - optionally Secret `conla-credentials` whose keys become env vars on every pod:
#     MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD or MLFLOW_TRACKING_TOKEN, cloud storage keys
#     when the pods have no workload identity (IRSA / GKE Workload Identity).
#
# Dashboard: bound to 127.0.0.1 in the head pod, so the job API (which runs any code) is not reachable
# from the pod network at all. `kubectl port-forward` still reaches it: it connects inside the pod's
# network namespace. The trade-off: the KubeRay operator cannot reach this dashboard either, so a RayJob
# cannot target this cluster with clusterSelector (the operator submits and polls jobs over the head
# Service); the RayJob manifests therefore create their own clusters, with the documented exception.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: conla
  labels:
    app.kubernetes.io/name: conla
spec:
  rayVersion: "2.61.0"
  # Token auth on: RAY_AUTH_MODE=token and the token from the Secret on every Ray container (and in
  # the operator's own requests). `secretName` needs KubeRay >= 1.6; with 1.5.x drop it, and the
  # operator generates a Secret named after the RayCluster instead.
  authOptions:
    mode: token
    secretName: conla-ray-auth
  enableInTreeAutoscaling: true
  autoscalerOptions:
    idleTimeoutSeconds: 600
    upscalingMode: Default
  headGroupSpec:
    rayStartParams:
      dashboard-host: "127.0.0.1"
      num-cpus: "0"                       # no tasks or Train workers on the head
    template:
      spec:
        # serviceAccountName: conla-ray   # a workload identity (IRSA) for bucket access, no keys
        containers:
          - name: ray-head
            image: registry.example.com/conla-ray:0.1.0
            imagePullPolicy: IfNotPresent
            env:
              - name: MLFLOW_TRACKING_URI
                valueFrom:
                  configMapKeyRef: {name: conla-mlflow, key: tracking_uri}
              - {name: HF_HUB_OFFLINE, value: "1"}
              - {name: TRANSFORMERS_OFFLINE, value: "1"}
            envFrom:
              - secretRef: {name: conla-credentials, optional: true}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              limits: {cpu: "8", memory: 32Gi}
              requests: {cpu: "8", memory: 32Gi}
            volumeMounts:
              - {name: data, mountPath: /data}
        volumes:
          - name: data
            persistentVolumeClaim: {claimName: conla-data}
  workerGroupSpecs:
    # Ray Data: `conla prepare` and CPU label-latents.
    - groupName: cpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 4
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: registry.example.com/conla-ray:0.1.0
              imagePullPolicy: IfNotPresent
              env:
                - name: MLFLOW_TRACKING_URI
                  valueFrom:
                    configMapKeyRef: {name: conla-mlflow, key: tracking_uri}
                - {name: HF_HUB_OFFLINE, value: "1"}
                - {name: TRANSFORMERS_OFFLINE, value: "1"}
              envFrom:
                - secretRef: {name: conla-credentials, optional: true}
              resources:
                limits: {cpu: "30", memory: 60Gi}
                requests: {cpu: "30", memory: 60Gi}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: conla-data}
    # Stage 1 (8 Train workers x 1 GPU x 8 CPUs) and GPU label-latents: one Train worker per pod, the
    # spare CPUs for Ray Data and the job driver.
    - groupName: gpu-1x
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams: {}
      template:
        spec:
          # nodeSelector: {node.kubernetes.io/instance-type: g5.4xlarge}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: registry.example.com/conla-ray:0.1.0
              imagePullPolicy: IfNotPresent
              env:
                - name: MLFLOW_TRACKING_URI
                  valueFrom:
                    configMapKeyRef: {name: conla-mlflow, key: tracking_uri}
                - {name: HF_HUB_OFFLINE, value: "1"}
                - {name: TRANSFORMERS_OFFLINE, value: "1"}
              envFrom:
                - secretRef: {name: conla-credentials, optional: true}
              resources:
                limits: {cpu: "12", memory: 48Gi, nvidia.com/gpu: "1"}
                requests: {cpu: "12", memory: 48Gi, nvidia.com/gpu: "1"}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: conla-data}
    # Stages 2 and 3 of the 7B policy: 8 Train workers x 1 GPU x 8 CPUs on one p4d/p5-class node. The
    # job driver merges the ZeRO-3 checkpoint and evaluates the export in its own memory: submit those
    # stages with --entrypoint-resources '{"conla_driver": 1}', a resource only this group has, so the
    # driver and then the Train workers land here. The Ray autoscaler picks any group that fits a
    # request (conla asks for GPUs, not a GPU model): keep maxReplicas 0 on a group a stage must not use.
    - groupName: gpu-8x
      replicas: 0
      minReplicas: 0
      maxReplicas: 1
      rayStartParams:
        # KubeRay's quoting for a JSON value; num-gpus given too, so that it need not parse it.
        resources: '"{\"conla_driver\": 1}"'
        num-gpus: "8"
      template:
        spec:
          # nodeSelector: {node.kubernetes.io/instance-type: p4d.24xlarge}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: registry.example.com/conla-ray:0.1.0
              imagePullPolicy: IfNotPresent
              env:
                - name: MLFLOW_TRACKING_URI
                  valueFrom:
                    configMapKeyRef: {name: conla-mlflow, key: tracking_uri}
                - {name: HF_HUB_OFFLINE, value: "1"}
                - {name: TRANSFORMERS_OFFLINE, value: "1"}
              envFrom:
                - secretRef: {name: conla-credentials, optional: true}
              resources:
                limits: {cpu: "90", memory: 900Gi, nvidia.com/gpu: "8"}
                requests: {cpu: "90", memory: 900Gi, nvidia.com/gpu: "8"}
              volumeMounts:
                - {name: data, mountPath: /data}
                - {name: scratch, mountPath: /tmp}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: conla-data}
            # Every rank writes its checkpoint shard to local disk before Ray Train copies it to
            # output.dir: about 100 GB per checkpoint of the 7B policy on this node.
            - name: scratch
              emptyDir: {sizeLimit: 500Gi}
