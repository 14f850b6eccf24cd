# Ray cluster launcher config for conla (`ray up`), with AWS as the example provider.
#
#   ray up cluster/ray-cluster.yaml          # from the repository root: "." below is the repository
#   ray dashboard cluster/ray-cluster.yaml   # SSH port-forward of the head's 127.0.0.1:8265 (keep it open)
#   RAY_AUTH_MODE=token ray job submit --runtime-env cluster/runtime_env.yaml --working-dir . -- python jobs/...
#   ray down cluster/ray-cluster.yaml
# Step by step, and every stage's command: docs/cluster.md.
#
# Before `ray up`, on your machine (both files are copied to every node by file_mounts below):
#   RAY_AUTH_MODE=token ray get-auth-token --generate        # the cluster's token -> ~/.ray/auth_token
#   mkdir -p ~/.conla && touch ~/.conla/cluster.env && chmod 600 ~/.conla/cluster.env
# ~/.conla/cluster.env holds the nodes' environment (MLFLOW_TRACKING_URI and the MLflow credentials,
# one VAR=value a line); it may stay empty. No credential is ever written in this file.
#
# Provider-specific parts are marked "AWS:"; for GCP/Azure replace `provider` and every `node_config`.
# Needs Ray 2.61.0 and boto3 on your machine (`pip install boto3`), and AWS credentials in your shell.

cluster_name: conla

# Workers across all node types; each type has its own limits below.
max_workers: 10
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2                       # AWS: pick the region that holds your data and GPU quota
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false              # `ray down` terminates nodes (stopped nodes still bill their disks)
  # AWS: restrict SSH to your network instead of Ray's default security group:
  # security_group:
  #   GroupName: conla-ray
  #   IpPermissions:
  #     - {FromPort: 22, ToPort: 22, IpProtocol: tcp, IpRanges: [{CidrIp: 203.0.113.0/24}]}

auth:
  ssh_user: ubuntu
  # ssh_private_key: ~/.ssh/conla.pem      # with KeyName in every node_config; else Ray creates a key pair

# The head runs the GCS, the dashboard (on 127.0.0.1 only), the autoscaler and the job drivers; it
# advertises no CPU so that no Ray task or Train worker lands on it. The job driver of stages 2 and 3
# merges the 7B ZeRO checkpoint and evaluates the export in its own memory: submit those with
# --entrypoint-resources '{"conla_driver": 1}', which only the 8-GPU node type has, so that the driver
# (and then the Train workers, onto the node already up) run there (docs/cluster.md).
# The autoscaler picks whichever node type fits a request: conla's scaling config asks for
# GPUs and CPUs, not a GPU model, so keep the 8-GPU type at max_workers: 0 while stage 1 runs on the
# 1-GPU nodes, and the 1-GPU type at 0 while the 7B stages run (edit, then
# `ray up --no-restart cluster/ray-cluster.yaml`: a plain `ray up` restarts Ray and ends running jobs).
head_node_type: head
available_node_types:
  head:
    min_workers: 0
    max_workers: 0
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.4xlarge           # AWS: 16 vCPU, 64 GiB
      # AWS: the same AMI on every node type, an AWS Deep Learning AMI with PyTorch and CUDA, e.g.
      # "Deep Learning OSS Nvidia Driver AMI GPU PyTorch (Ubuntu 22.04)". Look up its id in your region:
      #   aws ssm get-parameters-by-path --path /aws/service/deeplearning/ami/x86_64 --recursive \
      #     --query "Parameters[?contains(Name, 'pytorch')].[Name,Value]" --output text
      ImageId: ami-0123456789abcdef0      # placeholder: replace
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
      # AWS: an instance profile that may read/write your buckets (no keys on the nodes):
      # IamInstanceProfile: {Name: conla-ray-node}
  # Ray Data: `conla prepare` (decoding, spaCy labels) and CPU-only `label-latents`.
  cpu_worker:
    min_workers: 0
    max_workers: 4
    resources: {"CPU": 64}
    node_config:
      InstanceType: c6i.16xlarge          # AWS: 64 vCPU, 128 GiB
      ImageId: ami-0123456789abcdef0
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
  # Stage 1 (configs/stage1_ssv2.yaml: 8 Train workers x 1 GPU x 8 CPUs) and GPU label-latents: one
  # Train worker per node, the spare CPUs for Ray Data and the job driver.
  gpu_1x:
    min_workers: 0
    max_workers: 8
    resources: {"CPU": 16, "GPU": 1}
    node_config:
      InstanceType: g5.4xlarge            # AWS: 1x A10G 24 GB, 16 vCPU, 64 GiB
      ImageId: ami-0123456789abcdef0
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 300, VolumeType: gp3}
  # Stages 2 and 3 of the 7B policy (8 Train workers x 1 GPU x 8 CPUs, ZeRO-3, bf16) on one node.
  # Each checkpoint is written to local disk on every rank before it is reported to output.dir: size
  # the disk for the model and optimizer states of the whole node (about 100 GB for 7B).
  gpu_8x:
    min_workers: 0
    max_workers: 1
    resources: {"CPU": 96, "GPU": 8, "conla_driver": 1}
    node_config:
      InstanceType: p4d.24xlarge          # AWS: 8x A100 40 GB, 96 vCPU, 1152 GiB (p5.48xlarge: 8x H100, 192 vCPU)
      ImageId: ami-0123456789abcdef0
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 1000, VolumeType: gp3}

# Copied to every node before the setup commands. "." is the repository (run `ray up` from its root);
# the job code itself is uploaded with each `ray job submit --working-dir .`: this copy is what
# `pip install -e` installs the dependencies from.
file_mounts:
  "~/conla": "."
  "/home/ubuntu/.ray/auth_token": "~/.ray/auth_token"
  "/home/ubuntu/.conla/cluster.env": "~/.conla/cluster.env"

# Never copied to the nodes: the local venv (a CPU torch), outputs, the local MLflow store.
rsync_exclude:
  - ".venv"
  - "outputs"
  - "runs"
  - "sample_data"
  - "mlflow.db"
  - "mlruns"
  - "**/.git"
  - "**/.git/**"
  - "**/__pycache__"
  - ".pytest_cache"
  - ".ruff_cache"
  - "*.egg-info"
rsync_filter:
  - ".gitignore"

initialization_commands: []

# On every node. torch comes from the AMI's PyTorch venv (a CUDA build), never the CPU pin of the
# local install: the pip command below pins torch to the version already there, so pip cannot replace it.
setup_commands:
  - grep -qxF 'source /opt/pytorch/bin/activate' ~/.bashrc || echo 'source /opt/pytorch/bin/activate' >> ~/.bashrc   # AWS DLAMI: its PyTorch venv
  - grep -qxF 'export RAY_AUTH_MODE=token' ~/.bashrc || echo 'export RAY_AUTH_MODE=token' >> ~/.bashrc
  - chmod 600 ~/.ray/auth_token ~/.conla/cluster.env
  - >-
    python -c "import sys, torch; v = tuple(int(x) for x in torch.__version__.split('+')[0].split('.')[:2]);
    print('torch', torch.__version__, 'CUDA', torch.version.cuda);
    sys.exit(0 if v >= (2, 4) else 'conla needs torch >= 2.4 from the node image')"
  - pip install "ray[default,data,train,tune,serve]==2.61.0"
  - pip install -e ~/conla "torch==$(python -c 'import torch; print(torch.__version__)')"
  # Shared storage: every node must see the same /data (inputs, output.dir, checkpoints, models).
  # AWS: EFS or FSx for Lustre, e.g. (fill in your file system; needs nfs-common / the Lustre client):
  # - sudo mkdir -p /data && (mountpoint -q /data || sudo mount -t nfs4 -o nfsvers=4.1 fs-XXXX.efs.us-west-2.amazonaws.com:/ /data)
  - mountpoint -q /data || echo "WARNING - /data is not mounted on this node; jobs need shared storage there"

head_setup_commands: []
worker_setup_commands: []

# RAY_AUTH_MODE=token: a node without the token refuses to start instead of running an open cluster.
# The env file is exported into `ray start`, so the job drivers and all Ray workers inherit it.
head_start_ray_commands:
  - ray stop
  - >-
    if [ -f ~/.conla/cluster.env ]; then set -a; . ~/.conla/cluster.env; set +a; fi;
    ulimit -n 65536;
    RAY_AUTH_MODE=token ray start --head --port=6379 --object-manager-port=8076
    --dashboard-host=127.0.0.1 --dashboard-port=8265
    --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - >-
    if [ -f ~/.conla/cluster.env ]; then set -a; . ~/.conla/cluster.env; set +a; fi;
    ulimit -n 65536;
    RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --disable-usage-stats
