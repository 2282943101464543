# Two commands on a fresh machine: `make test` and `make demo`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
TORCH   := torch==2.13.0
export SDL_VIDEODRIVER ?= dummy
export SDL_AUDIODRIVER ?= dummy
export PYGAME_HIDE_SUPPORT_PROMPT ?= 1

.PHONY: setup test test-all demo lint bench clean

setup: $(STAMP)

# torch first: the CPU wheel on disk satisfies the project's torch range, so nothing big downloads.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e '.[dev,mujoco,ray]'  # ray: the --ray tests (a default install has none)
	touch $(STAMP)

# -n 2: two pytest workers (pytest-xdist), one per core: 5.5 min instead of 12.5 for the same tests on 2 cores
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not expensive" -n 2

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

demo: $(STAMP)
	$(BIN)/vidimit learn recordings/flapper --out runs/demo --seed 0 --force-new
	$(BIN)/vidimit evaluate runs/demo --episodes 20 --seed 1000

clean:
	rm -rf $(VENV) runs
