# Two entry points for a fresh machine (Python 3.11): `make fit` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup fit test clean

$(STAMP): pyproject.toml setup.py plugins/lfplatform-gated-fusion/pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[test,nuscenes]"
	$(BIN)/python -m pip install --quiet -e plugins/lfplatform-gated-fusion
	touch $(STAMP)

setup: $(STAMP)

fit: $(STAMP)
	$(BIN)/lfplatform fit +fusion=proposed +curriculum=uncertainty

test: $(STAMP)
	WANDB_MODE=disabled $(BIN)/python -m pytest -q --durations=15

clean:
	rm -rf $(VENV) outputs
