# The runtime env of every conla job on a Ray cluster (launcher or KubeRay RayCluster):
#   RAY_AUTH_MODE=token ray job submit --runtime-env cluster/runtime_env.yaml --working-dir . -- \
#     python jobs/<job>.py -c configs/<config>.yaml key=value ...
# --working-dir sets working_dir; the excludes below still apply to it. The RayJob manifests in
# cluster/kuberay/ carry the same env_vars in their runtimeEnvYAML.
#
# No credentials here, ever. MLflow credentials (MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD or
# MLFLOW_TRACKING_TOKEN) and cloud storage credentials come from the environment of the Ray nodes:
# a Kubernetes Secret (envFrom / secretKeyRef), an instance role, or the launcher's ~/.conla/cluster.env
# (see docs/cluster.md). The nodes' environment reaches the job driver and every Ray worker.
env_vars:
  # DeepSpeed's accelerator for the job driver (it merges the ZeRO checkpoint into fp32 weights). The
  # trainers set DS_ACCELERATOR again for each Train worker from scaling.use_gpu, and a Train worker's
  # value wins over this one, so a CPU config run on this cluster still gets "cpu" in its workers.
  DS_ACCELERATOR: "cuda"
  # Nothing is downloaded at run time: weights are local folders (model.pretrained=/data/models/...),
  # the tokenizer comes with them.
  HF_HUB_OFFLINE: "1"
  TRANSFORMERS_OFFLINE: "1"
  RAY_DATA_DISABLE_PROGRESS_BARS: "0"
  # MLFLOW_TRACKING_URI: deliberately not set here. Set it in the nodes' environment (ConfigMap on
  # KubeRay, ~/.conla/cluster.env with the launcher) or pass tracking.uri=... to the job, e.g.
  #   MLFLOW_TRACKING_URI: "http://mlflow.internal.example:5000"   # a server: several jobs can log at once
  # A URI with user:password@ in it is a credential: put those in the environment instead.
# gitignore-style, relative to the working dir (a leading / anchors at its root; no trailing / so that
# the folder itself is skipped, not only its files). .gitignore is honoured too; these keep the upload small
# even from a checkout whose .gitignore differs.
excludes:
  - "/.venv"
  - "/outputs"
  - "/runs"
  - "/sample_data"
  - "/mlflow.db"
  - "/mlruns"
  - "/.git"
  - "__pycache__"
  - ".pytest_cache"
  - ".ruff_cache"
  - "*.egg-info"
