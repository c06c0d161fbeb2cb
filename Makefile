# Two set-up-free entry points: `make leaderboard` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install test leaderboard bench clean checkpoints FORCE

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

# The shipped DP checkpoints, exactly as they were made: scripted demonstrations on the Oracle
# (`umiable collect`, seeds 0..N-1: data/<Task>.zarr holds DEMOS of them, data/<Task>-<N>.zarr
# N), then `umiable train` with its defaults (seed 0, 15k steps, lr 1e-3, batch 128, widths
# 32,64,128) unless a line says otherwise, then the inference-only export (runs/.../policy.pt),
# copied to runs/checkpoints/<Task>.pt: `make checkpoints` leaves the committed
# baselines/checkpoints/ as they are, and replaces them only when told to, with OVERWRITE=1
# (`make checkpoints OVERWRITE=1`, or a target in baselines/checkpoints/ named with it; without
# it such a target is refused before anything runs). It always remakes its targets (FORCE: a
# checkpoint already there would otherwise count as up to date); every step resumes if
# interrupted, and a finished run or a complete store is found done, so a remake of finished
# runs is the copy alone. Each recipe's validation figures (seeds 2000-2049, the Oracle and the
# validation-only LaggyOracle) are beside it; the test seeds 1000-1029 made no choice.
TASKS ?= OpenAndRetrieve PegInHole RotateValve PickAndPlace
DEMOS ?= 200
TRAIN = $(PY) -m umiable_bench.cli train --demo-style $(DEMO_STYLE)
OVERWRITE ?=
CHECKPOINTS = $(if $(filter 1,$(OVERWRITE)),baselines/checkpoints,runs/checkpoints)

ifneq ($(filter checkpoints,$(MAKECMDGOALS)),)
ifeq ($(CHECKPOINTS),baselines/checkpoints)
$(info make checkpoints: OVERWRITE=1: replacing the committed $(foreach t,$(TASKS),$(CHECKPOINTS)/$(t).pt))
else
$(info make checkpoints: writing $(foreach t,$(TASKS),$(CHECKPOINTS)/$(t).pt); the committed baselines/checkpoints/ are left as they are (OVERWRITE=1 replaces them))
endif
endif
ifneq ($(OVERWRITE),1)
ifneq ($(filter baselines/checkpoints/%,$(MAKECMDGOALS)),)
$(error $(filter baselines/checkpoints/%,$(MAKECMDGOALS)): a committed checkpoint; pass OVERWRITE=1 to replace it, or make runs/checkpoints/$(notdir $(firstword $(filter baselines/checkpoints/%,$(MAKECMDGOALS)))) to write it there)
endif
endif

checkpoints: $(foreach t,$(TASKS),$(CHECKPOINTS)/$(t).pt)

FORCE:

# The recipes' demonstration style (README, "The dataset store"): dart, the demonstrator's hand
# perturbed off its plan and every frame labelled with the way back. `umiable train
# --demo-style` refuses a store of another style, so a stale store in data/ is not trained on.
# A checkpoint not yet retrained on dart demonstrations keeps the clean style it was made with
# (target-specific below, on its recipe and its stores), so every recipe says how its
# checkpoint was made.
DEMO_STYLE = dart
baselines/checkpoints/RotateValve.pt runs/checkpoints/RotateValve.pt data/RotateValve-500.zarr: DEMO_STYLE = clean

# data/<Task>-Hand-<N>.zarr: recorded with the Hand (embodiments/hand.py), a person's
# force-limited hold, instead of the Oracle's weld
HAND = $(if $(findstring -Hand,$*),--plugin umiable_bench.embodiments.hand,)
data/%.zarr: | $(STAMP)
	$(PY) -m umiable_bench.cli $(HAND) collect --task $(firstword $(subst -, ,$*)) --style $(DEMO_STYLE) \
		--episodes $(if $(findstring -,$*),$(lastword $(subst -, ,$*)),$(DEMOS)) --out $@ \
		$(if $(HAND),--embodiment Hand,)

# PegInHole: 200 dart demonstrations (197 succeeded), one run (67 min on one shared thread).
# Validation, seeds 2000-2049 (`python -m umiable_bench.leaderboard.validate`): Oracle 50/50,
# LaggyOracle 40/50; the clean-demonstration checkpoint it replaced: 49/50 and 26/50.
baselines/checkpoints/PegInHole.pt runs/checkpoints/PegInHole.pt: FORCE | data/PegInHole.zarr
	$(TRAIN) --task PegInHole --data data/PegInHole.zarr --out runs/PegInHole
	mkdir -p $(@D) && cp runs/PegInHole/policy.pt $@

# PickAndPlace: 200 dart demonstrations (200 succeeded), one run (76 min on one shared thread).
# Validation, seeds 2000-2049: Oracle 49/50, LaggyOracle 22/50; the clean-demonstration
# checkpoint it replaced (that recipe had a second 15k-step run, a warm restart at lr 5e-4):
# 50/50 and 16/50. The same second run on these demonstrations (62 min more) gave 48/50 and
# 24/50, no measurable gain, so the recipe is one run.
baselines/checkpoints/PickAndPlace.pt runs/checkpoints/PickAndPlace.pt: FORCE | data/PickAndPlace.zarr
	$(TRAIN) --task PickAndPlace --data data/PickAndPlace.zarr --out runs/PickAndPlace
	mkdir -p $(@D) && cp runs/PickAndPlace/policy.pt $@

# OpenAndRetrieve: 200, 500 and 1000 dart demonstrations on the Oracle (all succeeded), four
# 15k-step runs, each a warm restart from the last one's EMA weights: the 200 (72 min on a
# shared core), again at lr 5e-4 (75 min), then the 500 (50 min), then the 1000 (41 min).
# Validation, seeds 2000-2049, Oracle / LaggyOracle after each run: 40/50 and 16/50, 47/50 and
# 15/50, 50/50 and 9/50, 49/50 and 17/50. The clean-demonstration checkpoint it replaced (the
# same four runs, chosen on seeds 1000-1049 before the validation split) scores 43/50 and 6/50.
# Then a fifth run on 1000 dart demonstrations recorded with the Hand (a person's force-limited
# hold, embodiments/hand.py; 994 succeeded), warm from the fourth at lr 5e-4 (44 min on a
# shared core). Validation, seeds 2000-2049, the measured / commanded anchor, against the
# fourth run's: Oracle 50/50 and 50/50 (49/50 and 50/50), LaggyOracle 15/50 and 48/50 (17/50
# and 46/50), the Hand 45/50 and 46/50 (36/50 and 33/50), by a rule fixed before it ran: the
# Oracle at 95% or more, and more successes on LaggyOracle and the Hand together.
baselines/checkpoints/OpenAndRetrieve.pt runs/checkpoints/OpenAndRetrieve.pt: FORCE | data/OpenAndRetrieve.zarr data/OpenAndRetrieve-500.zarr \
		data/OpenAndRetrieve-1000.zarr data/OpenAndRetrieve-Hand-1000.zarr
	$(TRAIN) --task OpenAndRetrieve --data data/OpenAndRetrieve.zarr --out runs/OpenAndRetrieve
	$(TRAIN) --task OpenAndRetrieve --data data/OpenAndRetrieve.zarr --out runs/OpenAndRetrieve-2 \
		--init-from runs/OpenAndRetrieve/last.pt --lr 5e-4
	$(TRAIN) --task OpenAndRetrieve --data data/OpenAndRetrieve-500.zarr --out runs/OpenAndRetrieve-500 \
		--init-from runs/OpenAndRetrieve-2/last.pt --lr 5e-4
	$(TRAIN) --task OpenAndRetrieve --data data/OpenAndRetrieve-1000.zarr --out runs/OpenAndRetrieve-1000 \
		--init-from runs/OpenAndRetrieve-500/last.pt --lr 5e-4
	$(TRAIN) --task OpenAndRetrieve --data data/OpenAndRetrieve-Hand-1000.zarr --out runs/OpenAndRetrieve-Hand \
		--init-from runs/OpenAndRetrieve-1000/policy.pt --lr 5e-4
	mkdir -p $(@D) && cp runs/OpenAndRetrieve-Hand/policy.pt $@

# RotateValve: 500 demonstrations, one run (200 gave 44/50, and warm restarts overfit: 32/50).
# Still the clean-demonstration checkpoint: on validation seeds 2000-2049 it scores Oracle
# 49/50, LaggyOracle 29/50; the same run on 500 dart demonstrations (55 min) scored 46/50 and
# 31/50, and a warm restart of that at lr 5e-4 (15k steps more, 83 min on a shared core) 47/50
# and 27/50: neither reaches the 95% a checkpoint needs, nor beats this one beyond noise.
baselines/checkpoints/RotateValve.pt runs/checkpoints/RotateValve.pt: FORCE | data/RotateValve-500.zarr
	$(TRAIN) --task RotateValve --data data/RotateValve-500.zarr --out runs/RotateValve-500s
	mkdir -p $(@D) && cp runs/RotateValve-500s/policy.pt $@

bench: $(STAMP)
	$(PY) benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) build dist *.egg-info
