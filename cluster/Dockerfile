# The image of the KubeRay manifests in cluster/kuberay/: Ray 2.61.0 with a CUDA build of torch and
# conla installed, the repository at /home/ray/conla (jobs/ and configs/ are read from there).
# Build from the repository root (only the folders copied below go into the image, never .venv):
#   docker build -f cluster/Dockerfile -t registry.example.com/conla-ray:0.1.0 .
#   docker push registry.example.com/conla-ray:0.1.0
# then put that name in the manifests' `image:` fields.
#
# Check before use (not verifiable offline): that the base tag exists, that the torch CUDA build
# matches the nodes' NVIDIA driver, and that `nvcc` is in the image (DeepSpeed JIT-builds its fused
# AdamW on GPU at the first step; with no CUDA toolkit in the base, build from a CUDA -devel base or
# set DS_BUILD_FUSED_ADAM=1 when installing deepspeed on one).
ARG RAY_IMAGE=rayproject/ray:2.61.0-py311-gpu
FROM ${RAY_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128

WORKDIR /home/ray/conla

# torch first, from the CUDA index: the package's own `torch>=2.4` is then already satisfied.
RUN pip install --no-cache-dir "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users conla ./conla
COPY --chown=ray:users jobs ./jobs
COPY --chown=ray:users configs ./configs
COPY --chown=ray:users cluster ./cluster

RUN pip install --no-cache-dir -e . "torch==${TORCH_VERSION}" \
    && python -c "import conla.cli, ray, torch; print('ray', ray.__version__, 'torch', torch.__version__, 'CUDA', torch.version.cuda)"

# Nothing is downloaded at run time.
ENV HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1
