# acch-servo, one image for every service (router, learner, sim_actor, monitor).
#   docker build -t acch-servo .                       (base python:3.11-slim)
#   docker build --build-arg BASE_IMAGE=acch-servo-base:bookworm -t acch-servo .
#                                                      (no registry: see docker/base-image.sh)
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 MUJOCO_GL=egl \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# headless MuJoCo rendering: EGL through Mesa (llvmpipe), OSMesa as the fallback
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends \
      libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1 libosmesa6 >/dev/null \
 && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY services services
RUN pip install -q . && acch-servo --help >/dev/null
# the run folder (checkpoints, status JSONL, figures): compose mounts a volume here
VOLUME /runs
ENTRYPOINT ["acch-servo"]
