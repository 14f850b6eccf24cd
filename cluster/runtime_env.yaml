# Passed with `ray job submit --runtime-env cluster/runtime_env.yaml`. No credentials here: the MLflow
# server and cloud storage credentials come from the cluster's environment.
env_vars:
  HF_HUB_OFFLINE: "1"
  TRANSFORMERS_OFFLINE: "1"
  RAY_DATA_DISABLE_PROGRESS_BARS: "0"
