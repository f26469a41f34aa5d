# Two commands for a newcomer: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint unit bench policy clean

venv: $(STAMP)

# CPU torch from its own pin first, so the project's torch requirement never pulls
# a multi-GB CUDA build; re-runs only when pyproject.toml changes.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test]'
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

bench: venv
	$(BIN)/python bench/sim_throughput.py
	$(BIN)/python bench/trainer_throughput.py

# Train the shipped policy from scratch (about 25 min on 2 cores), pick its best
# snapshot on validation seeds (about 6 min), and ship that.
POLICY_CMD := chaser train --config trainer_client/policies/recipe.json --steps 200000 --seed 1 --out runs/shipped --no-progress
policy: venv
	$(BIN)/$(POLICY_CMD)
	$(BIN)/python -m trainer_client.select runs/shipped --every 4 --episodes 3
	$(BIN)/python -m trainer_client.ship runs/shipped --policy-file best_policy.pt \
		--command "$(POLICY_CMD) && python -m trainer_client.select runs/shipped --every 4 --episodes 3"

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
