# syntax=docker/dockerfile:1
# chaser sim server: PyBullet envs over HTTP, one granian worker process (8 threads).
# One container is about one core: scale with `docker compose up --scale sim=N` or more
# Kubernetes replicas, never with more processes per container (envs live in memory).
#   docker build -f docker/sim.Dockerfile -t chaser-sim .
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim

# CPU torch by default: the package depends on torch and PyPI's default is a multi-GB
# CUDA build. The sim never runs a network, so it never needs the CUDA one.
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

RUN useradd --create-home --uid 10001 --user-group chaser
WORKDIR /home/chaser
USER 10001:10001

# Inside a container the server must listen beyond loopback; the token (CHASER_TOKEN)
# and the detector's URL (CHASER_DETECTOR_URL) come from the deployment.
ENV CHASER_SIM_HOST=0.0.0.0 \
    CHASER_SIM_PORT=8100 \
    CHASER_SIM_THREADS=8
EXPOSE 8100

HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-m", "chaser.healthcheck", "sim"]

# The server drains in-flight steps on SIGTERM (CHASER_SIM_GRACEFUL_TIMEOUT_S, 30 s).
STOPSIGNAL SIGTERM
CMD ["chaser", "sim", "serve"]
