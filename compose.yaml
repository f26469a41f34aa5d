# chaser on one Docker host: a detector, N sim workers, one trainer.
#
#   docker compose up --build --scale sim=4        # 4 sim workers, one per core
#   CHASER_TOKEN=$(openssl rand -hex 32) CHASER_SIMS_MIN=4 docker compose up --scale sim=4
#
# The trainer finds every sim replica by resolving the service name `sim` (Docker's
# DNS answers it with every container's address: CHASER_SIMS=dns+http://sim:8100),
# the same spec that finds the pods behind the Kubernetes headless Service in
# docker/k8s/. Checkpoints and logs live in the named volume `runs`; a restarted
# trainer resumes from them. Only loopback ports of the host are published.
name: chaser

x-token: &token
  # Empty (the default) turns the token off; set it whenever a port leaves the host.
  CHASER_TOKEN: ${CHASER_TOKEN:-}

services:
  detector:
    image: chaser-detector:latest
    build:
      context: .
      dockerfile: docker/detector.Dockerfile
    environment:
      <<: *token
      CHASER_DETECTOR_HOST: 0.0.0.0
      CHASER_DETECTOR_PORT: "8200"
      CHASER_DETECTOR_WORKERS: "1"
      CHASER_DETECTOR_THREADS: "4"
    expose:
      - "8200"
    ports:
      - "127.0.0.1:8200:8200"
    healthcheck:
      test: ["CMD", "python", "-m", "chaser.healthcheck", "detector"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    stop_grace_period: 20s
    restart: unless-stopped

  sim:
    image: chaser-sim:latest
    build:
      context: .
      dockerfile: docker/sim.Dockerfile
    environment:
      <<: *token
      CHASER_SIM_HOST: 0.0.0.0
      CHASER_SIM_PORT: "8100"
      CHASER_SIM_THREADS: "8"
      CHASER_SIM_MAX_ENVS: "64"
      CHASER_DETECTOR_URL: http://detector:8200
    expose:
      - "8100"
    # One host port per replica (for the live view, http://127.0.0.1:8101/view);
    # a range, so that --scale never asks two containers for the same port.
    ports:
      - "127.0.0.1:8101-8108:8100"
    healthcheck:
      test: ["CMD", "python", "-m", "chaser.healthcheck", "sim"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    depends_on:
      detector:
        condition: service_healthy
    # Longer than the server's 30 s graceful timeout, so in-flight steps finish.
    stop_grace_period: 35s
    restart: unless-stopped

  trainer:
    image: chaser-trainer:latest
    build:
      context: .
      dockerfile: docker/trainer.Dockerfile
    environment:
      <<: *token
      CHASER_SIMS: dns+http://sim:8100
      CHASER_SIMS_MIN: ${CHASER_SIMS_MIN:-1}
      CHASER_SIMS_WAIT_S: "120"
      CHASER_TRAIN_OUT: /runs/train
      CHASER_TRAIN_STEPS: ${CHASER_TRAIN_STEPS:-200000}
      CHASER_TRAIN_ENVS: ${CHASER_TRAIN_ENVS:-8}
    volumes:
      - runs:/runs
    depends_on:
      sim:
        condition: service_healthy
    restart: on-failure

volumes:
  runs: {}
