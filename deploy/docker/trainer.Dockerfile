# syntax=docker/dockerfile:1
# The trainer's CUDA image: `trainer` on a GPU node (and a Ray GPU worker, which is how
# `ray job submit` reaches that node). Build from the repository root:
#   docker build -f deploy/docker/trainer.Dockerfile -t contact-factory:trainer .
#   docker run --gpus all contact-factory:trainer --home s3://BUCKET/factory --dataset v1 --device cuda
#
# Why a plain Python base and not FROM pytorch/pytorch or nvidia/cuda: `pip install .` over an
# image's own torch may replace it with another build (a second multi-gigabyte copy) when that
# torch is older than pyproject.toml's lower bound. PyTorch's CUDA wheels bring the CUDA runtime,
# cuDNN and NCCL as pip packages, so a plain Python base and the CUDA wheel index give a torch
# within pyproject.toml's range; the host supplies only the driver (through the NVIDIA container
# toolkit). Change TORCH_INDEX for a torch built for another CUDA.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
FROM ${PYTHON_IMAGE}

ARG TORCH_INDEX=https://download.pytorch.org/whl/cu128
ARG GIT_COMMIT=unknown
LABEL org.opencontainers.image.title="contact-factory trainer (CUDA)" \
      org.opencontainers.image.revision="${GIT_COMMIT}"

# `trainer eval` renders with MuJoCo through EGL: NVIDIA's EGL on a GPU node (the toolkit mounts
# it when the capabilities below include graphics), Mesa's llvmpipe anywhere else. rsync and
# wget as in factory.Dockerfile (`ray up`'s file copies, KubeRay's probes).
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libopengl0 libglib2.0-0 \
        rsync wget ca-certificates \
    && rm -rf /var/lib/apt/lists/*

# No NVIDIA_VISIBLE_DEVICES here: on Kubernetes the device plugin sets it to the GPUs a pod was
# given, and an image default of "all" would hand every GPU to pods that asked for none.
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics

WORKDIR /opt/contact-factory/src
COPY pyproject.toml README.md ./
COPY factory ./factory
COPY workers ./workers
COPY schemas ./schemas
COPY api ./api
COPY trainer ./trainer
COPY cluster ./cluster
COPY deploy ./deploy
RUN pip install --extra-index-url "${TORCH_INDEX}" . "ray[default]" \
    && rm -rf /opt/contact-factory/src/build \
    && python -c "import torch; assert torch.version.cuda, torch.__version__"

RUN useradd --create-home --uid 1000 --shell /bin/bash factory
USER factory
ENV HOME=/home/factory
WORKDIR /home/factory

# As a Ray worker the image is started with its entrypoint replaced: KubeRay sets the
# container's command, and deploy/ray/cluster.yaml passes --entrypoint= to `docker run`.
ENTRYPOINT ["trainer"]
CMD ["--help"]
