# C2T developer entry points. Both targets create .venv and install the package on first use.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test lint format bench clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (C2T needs Python 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch is pinned in the same install so pip takes the CPU build instead of a multi-GB CUDA one.
	# Extras llm (llama.cpp judges), sumo (sumo-rl adapter) and cluster (SLURM launcher, Ray)
	# are installed too, so that their integration tests really run; llama-cpp-python compiles
	# from source (portable build).
	CMAKE_ARGS="-DGGML_NATIVE=OFF" $(PY) -m pip install --quiet -e ".[dev,llm,sumo,cluster]" "torch==2.13.0"
	touch $(STAMP)

# The main job on the embedded default scenario (no dataset needed): collect -> captions -> pairs
# -> rubric labels -> scorer -> MAPPO ext and c2t -> comparison with FixedTime and MaxPressure.
demo: $(STAMP)
	$(VENV)/bin/c2t pipeline --scenario grid_3x4 --budget demo --out outputs/demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(STAMP)
	$(PY) benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
