# Two set-up-free entry points: `make leaderboard` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install test leaderboard bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# e.g. make leaderboard LEADERBOARD_ARGS="--episodes 5 --workers 2"
LEADERBOARD_ARGS ?=
leaderboard: $(STAMP)
	$(PY) -m umiable_bench.cli leaderboard $(LEADERBOARD_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) build dist *.egg-info
