# Two commands for a newcomer: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint unit fuzz bench bench-scaling images policy detector clean

venv: $(STAMP)

# CPU torch from its own pin first, so the project's torch requirement never pulls
# a multi-GB CUDA build; re-runs only when pyproject.toml changes.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test]'
	# MAVProxy, the ground station the MAVLink tests fly against, without its GUI
	# extras: its declared opencv-python would replace the headless OpenCV with a
	# build that needs libGL, and vtk alone is ~100 MB.
	$(BIN)/pip install --quiet --disable-pip-version-check --no-deps 'mavproxy>=1.8'
	$(BIN)/pip install --quiet --disable-pip-version-check pyserial defusedxml pynmeagps
	touch $(STAMP)

# The main job: evaluate the shipped policy and the PID on every scenario, write the
# report. `make demo TRAIN=1` first trains a fresh policy for a few minutes.
demo: venv
	$(BIN)/chaser demo $(if $(TRAIN),--train)

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

unit: venv
	$(BIN)/pytest -q

test: lint unit

# schemathesis against each service's /openapi.json: 1000 generated requests per service
# (the default test run sends 100) with a fresh seed each time; zero 5xx is the bar.
FUZZ_REQUESTS ?= 1000
FUZZ_SEED ?= $(shell date +%s)
fuzz: venv
	CHASER_FUZZ_REQUESTS=$(FUZZ_REQUESTS) CHASER_FUZZ_SEED=$(FUZZ_SEED) $(BIN)/pytest -q -s tests/test_fuzz.py

bench: venv
	$(BIN)/python bench/sim_throughput.py
	$(BIN)/python bench/trainer_throughput.py
	$(BIN)/python bench/detector.py
	$(BIN)/python bench/detector_training.py
	$(BIN)/python bench/load.py
	$(BIN)/python bench/hot_path.py
	$(BIN)/python bench/servers.py
	$(BIN)/python bench/peers.py

# Aggregate env steps/s with 1, 2 and 4 sim servers, oracle and vision (about 3 min).
bench-scaling: venv
	$(BIN)/python bench/scaling.py

# The three images (needs a Docker engine); TORCH_INDEX=.../whl/cu128 for a CUDA trainer.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
images:
	docker build -f docker/sim.Dockerfile -t chaser-sim .
	docker build -f docker/detector.Dockerfile -t chaser-detector .
	docker build -f docker/trainer.Dockerfile --build-arg TORCH_INDEX=$(TORCH_INDEX) -t chaser-trainer .

# Train the shipped policy from scratch (about 25 min on 2 cores), pick its best
# snapshot on validation seeds (about 6 min), and ship that.
POLICY_CMD := chaser train --config trainer_client/policies/recipe.json --steps 200000 --seed 1 --out runs/shipped --no-progress
policy: venv
	$(BIN)/$(POLICY_CMD)
	$(BIN)/python -m trainer_client.select runs/shipped --every 4 --episodes 3
	$(BIN)/python -m trainer_client.ship runs/shipped --policy-file best_policy.pt \
		--command "$(POLICY_CMD) && python -m trainer_client.select runs/shipped --every 4 --episodes 3"

# Generate the detector's data (textured ground and façades in half the episodes, the
# intruder 5-25 degrees under the chaser in 3 of 10), train
# the shipped detector weights and write their model card with the measured oracle noise
# (on 2 cores about 40-60 min for the frames and the calibration frames, 32-50 for the
# first stage's training with its frames decoded first, 3-5 for its card, which sets
# the threshold it keeps beside the crop stage, 16 for the crop stage, 5 for the card of
# both stages, by the machine's state; training takes 9 GB of memory for the decoded frames).
DETECTOR_DATA_CMD := chaser detector dataset --out data/detector --train 15000 --val 2400 --test 2000 --calib 4000 --seed 0 --below-prob 0.3
DETECTOR_TRAIN_CMD := chaser detector train --data data/detector --out runs/detector/one_stage.pt --epochs 60 --batch 32 --lr 3e-3 --seed 0 --threads 2 --workers 0 --cache-frames --precision auto --max-minutes 55 --eval-split val --regress-area neighbourhood --min-radius 1 --iou-weight 1 --negative-weight 10
DETECTOR_CROPS_CMD := chaser detector train-crops --data data/detector --weights runs/detector/one_stage.pt --out detector_service/weights/detector.pt --epochs 12 --batch 256 --lr 3e-3 --seed 0 --threads 2 --width 24 --downsamples 3 --jitter-windows 2 --precision auto
detector: venv
	$(BIN)/$(DETECTOR_DATA_CMD)
	$(BIN)/$(DETECTOR_TRAIN_CMD)
	$(BIN)/python -m detector_service.card --data data/detector --weights runs/detector/one_stage.pt \
		--command "$(DETECTOR_DATA_CMD) && $(DETECTOR_TRAIN_CMD)"
	$(BIN)/$(DETECTOR_CROPS_CMD)
	$(BIN)/python -m detector_service.card --data data/detector \
		--command "$(DETECTOR_DATA_CMD) && $(DETECTOR_TRAIN_CMD) && python -m detector_service.card --data data/detector --weights runs/detector/one_stage.pt && $(DETECTOR_CROPS_CMD)"

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
