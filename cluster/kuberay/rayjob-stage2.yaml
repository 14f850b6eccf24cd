# Stage 2 of the 7B policy (latent action pretraining, configs/stage2_7b.yaml: 8 Train workers x 1 GPU,
# ZeRO-3, bf16) as a KubeRay RayJob on one 8-GPU node (p4d / p5 class). KubeRay operator >= 1.6,
# Ray 2.61.0, API ray.io/v1.
#   kubectl apply -f cluster/kuberay/rayjob-stage2.yaml
#   kubectl get rayjob conla-stage2-7b -w
#   kubectl logs -f job/conla-stage2-7b
# Reads the latents written by label-latents and a local LLaVA-1.5-7B folder on the PVC
# (`conla plan-memory -c configs/stage2_7b.yaml` gives the per-GPU memory). Needs the image, PVC
# `conla-data`, Secret `conla-ray-auth`, ConfigMap `conla-mlflow` and optionally Secret
# `conla-credentials` described in raycluster.yaml. Re-applying it resumes from the last checkpoint
# under output.dir, in the same MLflow run (stage2-stage2_7b), as long as the GPU count is the same.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: conla-stage2-7b
  labels:
    app.kubernetes.io/name: conla
    conla/stage: stage2
spec:
  entrypoint: >-
    python /home/ray/conla/jobs/stage2.py -c /home/ray/conla/configs/stage2_7b.yaml
    model.pretrained=/data/models/llava-1.5-7b-hf data.dir=/data/conla/latents/ssv2
    output.dir=/data/conla/runs/stage2_7b
  runtimeEnvYAML: |
    env_vars:
      DS_ACCELERATOR: "cuda"
      HF_HUB_OFFLINE: "1"
      TRANSFORMERS_OFFLINE: "1"
      RAY_DATA_DISABLE_PROGRESS_BARS: "0"
  # The driver merges the ZeRO-3 checkpoint into fp32 weights and evaluates the export in its own
  # memory: 8 CPUs put it on the 8-GPU pod (the head advertises none), which has the memory for it.
  entrypointNumCpus: 8
  submissionMode: K8sJobMode
  backoffLimit: 2
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
      secretName: conla-ray-auth          # KubeRay >= 1.6; with 1.5.x drop it (the operator generates one)
    headGroupSpec:
      rayStartParams:
        # dashboard-host exception: 0.0.0.0, not 127.0.0.1. The KubeRay operator submits this job and
        # polls its status over the head Service (port 8265), which needs the dashboard on the pod
        # network. Token auth stays on; the Service is ClusterIP only; limit who may reach port 8265
        # with a NetworkPolicy (docs/cluster.md).
        dashboard-host: "0.0.0.0"
        num-cpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: registry.example.com/conla-ray:0.1.0
              imagePullPolicy: IfNotPresent
              env:
                - name: MLFLOW_TRACKING_URI
                  valueFrom:
                    configMapKeyRef: {name: conla-mlflow, key: tracking_uri}
              envFrom:
                - secretRef: {name: conla-credentials, optional: true}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
              resources:
                limits: {cpu: "4", memory: 16Gi}
                requests: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: conla-data}
    workerGroupSpecs:
      - groupName: gpu-8x
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams: {}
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
              # Every rank writes its checkpoint shard here before Ray Train copies it to output.dir.
              - name: scratch
                emptyDir: {sizeLimit: 500Gi}
