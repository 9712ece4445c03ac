# syntax=docker/dockerfile:1
# The factory's CPU image: the job service (`factory serve`), the Ray head and the Ray workers
# that plan and execute demos. Build from the repository root:
#   docker build -f deploy/docker/factory.Dockerfile -t contact-factory:cpu .
#
# It starts nothing by itself: the Ray cluster configs (deploy/ray/cluster.yaml,
# deploy/k8s/raycluster.yaml) run `ray start` and `factory serve` in it, so the default command
# only prints the CLI's help. No ENTRYPOINT: `ray up` runs the image as `docker run ... bash`.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
FROM ${PYTHON_IMAGE}

# CPU wheels of torch (the trainer's CUDA wheels are gigabytes the factory never uses). Pip
# prefers 2.x.y+cpu from this index over PyPI's 2.x.y: a local version label sorts higher.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# Recorded as a label only: the image has no .git, so manifests it writes carry git_commit null.
ARG GIT_COMMIT=unknown
LABEL org.opencontainers.image.title="contact-factory (CPU)" \
      org.opencontainers.image.revision="${GIT_COMMIT}"

# MuJoCo renders offscreen through EGL; without a GPU, Mesa's EGL and llvmpipe do it
# (libegl-mesa0, libgl1-mesa-dri), and PyOpenGL loads libOpenGL.so.0 (libopengl0). ffmpeg comes
# with the imageio-ffmpeg wheel. rsync: `ray up` copies its bootstrap files into the container
# with `rsync -e 'docker exec'`. wget: KubeRay's liveness and readiness probes call it.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libopengl0 libglib2.0-0 \
        rsync wget ca-certificates \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl

WORKDIR /opt/contact-factory/src
COPY pyproject.toml README.md ./
COPY factory ./factory
COPY workers ./workers
COPY schemas ./schemas
COPY api ./api
COPY trainer ./trainer
COPY cluster ./cluster
COPY deploy ./deploy
# ray[default]: the dashboard, which `ray job submit` and KubeRay's probes talk to; boto3: the
# autoscaler on a `ray up` head launches EC2 workers with it.
RUN pip install --extra-index-url "${TORCH_INDEX}" . "ray[default]" boto3 \
    && rm -rf /opt/contact-factory/src/build

# Ray reads HOME from the image's environment to place ~/ray_bootstrap_config.yaml.
RUN useradd --create-home --uid 1000 --shell /bin/bash factory
USER factory
ENV HOME=/home/factory
WORKDIR /home/factory

# 8000: the job service (bound to 127.0.0.1 in the cluster configs; reach it by port forwarding);
# 6379: Ray's GCS; 8265: Ray's dashboard and job API.
EXPOSE 8000 6379 8265
CMD ["factory", "--help"]
