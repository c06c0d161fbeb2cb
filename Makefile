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
# Oracle (seeds 0..DEMOS-1), then `umiable train` with its defaults (seed 0: 15k steps, lr
# 1e-3), then the inference-only export. The WARM_TASKS get a second 15k-step run, a warm
# restart from the first run's EMA weights at lr 5e-4 (`train --init-from`): PickAndPlace's
# validation loss was still falling at 15k steps (38/50 -> 46/50 on the Oracle; the same restart
# overfit RotateValve, 44/50 -> 32/50). OpenAndRetrieve and RotateValve do not ship yet (below
# 90% on the Oracle). Each step resumes if interrupted: rerun `make checkpoints`.
TASKS ?= OpenAndRetrieve PegInHole RotateValve PickAndPlace
WARM_TASKS := PickAndPlace
DEMOS ?= 200
checkpoints: $(foreach t,$(TASKS),baselines/checkpoints/$(t).pt)

data/%.zarr: | $(STAMP)
	$(PY) -m umiable_bench.cli collect --task $* --episodes $(DEMOS) --out $@

baselines/checkpoints/%.pt: | data/%.zarr
	$(PY) -m umiable_bench.cli train --task $* --data data/$*.zarr --out runs/$*
	mkdir -p baselines/checkpoints
	cp runs/$*/policy.pt $@

define warm_restart
baselines/checkpoints/$(1).pt: | data/$(1).zarr
	$$(PY) -m umiable_bench.cli train --task $(1) --data data/$(1).zarr --out runs/$(1)
	$$(PY) -m umiable_bench.cli train --task $(1) --data data/$(1).zarr --out runs/$(1)-2 \
		--init-from runs/$(1)/last.pt --lr 5e-4
	mkdir -p baselines/checkpoints
	cp runs/$(1)-2/policy.pt $$@
endef
$(foreach t,$(WARM_TASKS),$(eval $(call warm_restart,$(t))))

bench: $(STAMP)
	$(PY) benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) build dist *.egg-info
