# syntax=docker/dockerfile:1
# chaser trainer: DDPG against every sim server it discovers (CHASER_SIMS), resuming
# its run from the checkpoint in CHASER_TRAIN_OUT after any restart.
#   docker build -f docker/trainer.Dockerfile -t chaser-trainer .
# CUDA image (the pip wheels bundle CUDA; the host needs the NVIDIA container toolkit):
#   docker build -f docker/trainer.Dockerfile \
#     --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 -t chaser-trainer:cuda .
#   docker run --gpus all -e CHASER_TRAIN_DEVICE=cuda ... chaser-trainer:cuda
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"

WORKDIR /src
COPY pyproject.toml README.md ./
COPY shared_schemas ./shared_schemas
COPY sim_server ./sim_server
COPY detector_service ./detector_service
COPY trainer_client ./trainer_client
COPY chaser ./chaser
RUN pip install . && rm -rf /src

# /runs is created here, owned by the user, so a fresh named volume mounted on it
# inherits that owner and the non-root trainer can write its checkpoints.
RUN useradd --create-home --uid 10001 --user-group chaser \
    && mkdir -p /runs && chown 10001:10001 /runs
WORKDIR /home/chaser
USER 10001:10001

ENV CHASER_SIMS=dns+http://sim:8100 \
    CHASER_TRAIN_OUT=/runs/train
VOLUME ["/runs"]

# The trainer serves nothing: there is no /healthz to probe. Its liveness is its
# exit status (compose restarts it on failure, a Kubernetes Job retries it) and its
# progress is in CHASER_TRAIN_OUT (train.csv, events.jsonl, TensorBoard).
HEALTHCHECK NONE

# --resume is harmless on a fresh volume and continues the run after any restart.
CMD ["chaser", "train", "--resume", "--no-progress"]
