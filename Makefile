# Two set-up-free entry points: `make leaderboard` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install test leaderboard bench clean checkpoints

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

# The shipped DP checkpoints, exactly as they were made: the scripted demonstrations on the
# Oracle (seeds 0..DEMOS-1), then `umiable train` with its defaults (seed 0), then the
# inference-only export. Each step resumes if interrupted: rerun `make checkpoints`.
TASKS ?= OpenAndRetrieve PegInHole RotateValve PickAndPlace
DEMOS ?= 200
checkpoints: $(foreach t,$(TASKS),baselines/checkpoints/$(t).pt)

data/%.zarr: | $(STAMP)
	$(PY) -m umiable_bench.cli collect --task $* --episodes $(DEMOS) --out $@

baselines/checkpoints/%.pt: | data/%.zarr
	$(PY) -m umiable_bench.cli train --task $* --data data/$*.zarr --out runs/$*
	mkdir -p baselines/checkpoints
	cp runs/$*/policy.pt $@

bench: $(STAMP)
	$(PY) benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) build dist *.egg-info
