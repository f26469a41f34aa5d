# syntax=docker/dockerfile:1
# chaser detector service: the CenterNet-style drone detector over HTTP (granian,
# 1 worker x 4 threads x 1 torch thread by default; stateless, so any replica count).
#   docker build -f docker/detector.Dockerfile -t chaser-detector .
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim

# CPU torch by default (the model is ~86 k parameters: a core runs a frame in ~1 ms).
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

# The shipped weights are installed with the package; CHASER_DETECTOR_WEIGHTS points
# at others (a mounted file).
ENV CHASER_DETECTOR_HOST=0.0.0.0 \
    CHASER_DETECTOR_PORT=8200 \
    CHASER_DETECTOR_WORKERS=1 \
    CHASER_DETECTOR_THREADS=4
EXPOSE 8200

HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-m", "chaser.healthcheck", "detector"]

STOPSIGNAL SIGTERM
CMD ["chaser", "detector", "serve"]
