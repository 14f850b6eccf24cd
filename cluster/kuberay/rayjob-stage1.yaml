# Stage 1 (the latent action model, configs/stage1_ssv2.yaml: 8 Train workers x 1 GPU, ZeRO-2, bf16)
# as a KubeRay RayJob: the operator creates a RayCluster, submits the entrypoint, and deletes the
# cluster after the job ends. KubeRay operator >= 1.6, Ray 2.61.0, API ray.io/v1.
#   kubectl apply -f cluster/kuberay/rayjob-stage1.yaml
#   kubectl get rayjob conla-stage1-ssv2 -w
#   kubectl logs -f job/conla-stage1-ssv2         # the submitter follows the job's log
# Needs the image, PVC `conla-data`, Secret `conla-ray-auth`, ConfigMap `conla-mlflow` and optionally
# Secret `conla-credentials` described in raycluster.yaml. Inputs and outputs are absolute paths on
# the PVC: re-applying this RayJob after a failure (or a retry under backoffLimit) resumes from the
# last checkpoint under output.dir, in the same MLflow run (stage1-stage1_ssv2).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: conla-stage1-ssv2
  labels:
    app.kubernetes.io/name: conla
    conla/stage: stage1
spec:
  # The code is in the image (cluster/Dockerfile), at /home/ray/conla.
  entrypoint: >-
    python /home/ray/conla/jobs/stage1.py -c /home/ray/conla/configs/stage1_ssv2.yaml
    data.dir=/data/conla/prepare/ssv2 output.dir=/data/conla/runs/stage1_ssv2
  # The env vars of cluster/runtime_env.yaml. MLFLOW_TRACKING_URI and any credential come from the
  # pods' environment (ConfigMap / Secret below), never from here.
  runtimeEnvYAML: |
    env_vars:
      DS_ACCELERATOR: "cuda"
      HF_HUB_OFFLINE: "1"
      TRANSFORMERS_OFFLINE: "1"
      RAY_DATA_DISABLE_PROGRESS_BARS: "0"
  # The head advertises no CPU: one CPU for the driver puts it on a GPU worker pod.
  entrypointNumCpus: 1
  submissionMode: K8sJobMode
  # Each retry creates a new RayCluster and submits the same entrypoint, which resumes from the last
  # checkpoint. Crashed Train workers inside one attempt are restarted by checkpoint.max_failures.
  backoffLimit: 2
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600           # keep the finished cluster an hour for `kubectl logs` / the dashboard
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
      secretName: conla-ray-auth          # KubeRay >= 1.6; with 1.5.x drop it (the operator generates one)
    headGroupSpec:
      rayStartParams:
        # dashboard-host exception: 0.0.0.0, not 127.0.0.1. In a RayJob the KubeRay operator submits
        # the job (through the submitter pod) and polls its status over the head Service, port 8265,
        # so the dashboard must listen on the pod network. Token auth stays on (authOptions above: the
        # operator and the submitter send the token); the Service is ClusterIP only, never exposed;
        # restrict who may reach port 8265 with a NetworkPolicy (docs/cluster.md).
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
      # 8 pods x 1 GPU: one Train worker (8 CPUs) each, 4 CPUs left for Ray Data and the driver.
      - groupName: gpu-1x
        replicas: 8
        minReplicas: 8
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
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
                  limits: {cpu: "12", memory: 48Gi, nvidia.com/gpu: "1"}
                  requests: {cpu: "12", memory: 48Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: data, mountPath: /data}
            volumes:
              - name: data
                persistentVolumeClaim: {claimName: conla-data}
