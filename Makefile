# Shortcuts for the commands of the README and the docs site.
VENV ?= .venv
PIPFLAGS ?=
PY := $(VENV)/bin/python

RLLIB_VENV ?= .venv-rllib
BENCHMARL_VENV ?= .venv-benchmarl
RLLIB_PY := $(RLLIB_VENV)/bin/python

.PHONY: setup lock test-latest test-boundscheck main learned identify test test-slow test-numerics spread spread-run lint typecheck \
	bench figures traps grasp-attacks rllib-setup test-rllib rllib-speed benchmarl-setup test-benchmarl \
	benchmarl benchmarl-sensing docs docs-serve clean-numba-cache

# Every venv CI makes installs the pinned stack of requirements/ (pip constraints written
# by `make lock`), so that a new release upstream cannot turn main red; pyproject.toml
# keeps its ranges for users. The build backend is pinned too (--no-build-isolation: the
# venv's own setuptools builds the editable install).
LOCKED = -m pip install $(PIPFLAGS) -c requirements/$(1).txt
setup:
	python3 -m venv $(VENV)
	$(PY) $(call LOCKED,main) pip setuptools wheel
	$(PY) $(call LOCKED,main) torch==2.13.0
	$(PY) $(call LOCKED,main) --no-build-isolation -e ".[all]"
	$(VENV)/bin/dbb-gym warmup

# Regenerate the locks from the ranges (each in a fresh venv; ~10 min): .ci/lock.
lock:
	.ci/lock

# Meet an upgrade on purpose (not in .ci/run): the newest releases the ranges admit, then
# lint, typecheck and the default suite.
LATEST_VENV ?= .venv-latest
test-latest:
	rm -rf $(LATEST_VENV)
	python3 -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/python -m pip install $(PIPFLAGS) --upgrade pip
	$(LATEST_VENV)/bin/python -m pip install $(PIPFLAGS) torch==2.13.0
	$(LATEST_VENV)/bin/python -m pip install $(PIPFLAGS) --upgrade --upgrade-strategy eager \
		-e ".[all]"
	$(MAKE) lint typecheck test VENV=$(LATEST_VENV)

main: setup
	$(PY) agents/evaluate.py --out results --jobs 2

# The learning runs of docs/learning.md (3 seeds x centralised residual, decentralised residual, plain
# PPO and two ablations: 15 runs, about 1.5 h on one core each) and their held-out
# evaluation and validation.
LEARN := --total-timesteps 1000000 --out runs/learned --no-progress
learned:
	for s in 0 1 2; do \
	  $(PY) agents/train.py --recipe residual $(LEARN) --seed $$s --exp-name residual; \
	  $(PY) agents/train_marl.py --recipe residual $(LEARN) --seed $$s --exp-name residual; \
	  $(PY) agents/train.py --shield $(LEARN) --seed $$s --exp-name plain; \
	  $(PY) agents/train.py --recipe residual --observe-correction $(LEARN) --seed $$s \
	    --exp-name observe; \
	  $(PY) agents/train.py --recipe residual --train-on-applied $(LEARN) --seed $$s \
	    --exp-name applied; \
	done
	$(PY) agents/evaluate.py --out docs/evaluation/learned --no-shipped --no-unshielded \
	  --jobs 2 --horizon 60 --models runs/learned/*v0__*/model.zip \
	  --marl-models runs/learned/*parallel__*/model.zip --runs runs/learned/*
	$(PY) agents/evaluate.py --out docs/evaluation/validation --scenario-seed 2026 --no-presets \
	  --no-shipped --no-unshielded --no-pool-seeds --jobs 2 \
	  --models runs/learned/*v0__residual*/model.zip \
	  --marl-models runs/learned/*parallel__residual*/model.zip

identify:
	$(VENV)/bin/dbb-gym identify --configuration 1 --samples 7 --json out/identify.json
	$(VENV)/bin/dbb-gym observability --configurations 1 --out out/observability

test:
	$(PY) -m pytest

test-slow:
	$(PY) -m pytest -m slow

# The numerics-sensitive tests again under another code-generation target, so that a test
# passing only on one CPU fails here first: numba compiles for its generic CPU (into its
# own cache), numpy's SIMD dispatch targets are off (its baseline kernels run) and glibc's
# AVX2/FMA variants of libm are off. OpenBLAS keeps its kernel (docs/design.md §0,
# Numerics across CPUs).
NUMERICS_TESTS := tests/test_reference_rollouts.py tests/test_reproduce.py \
	tests/test_sheet.py tests/test_model_kernels.py tests/test_compiled_rows.py \
	tests/test_filter_backends.py
NPY_DISPATCH = $(shell $(PY) -c "from numpy._core._multiarray_umath \
	import __cpu_dispatch__ as d; print(' '.join(d))")
SECOND_TARGET = NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=.numba-generic \
	NPY_DISABLE_CPU_FEATURES='$(NPY_DISPATCH)' GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA
test-numerics:
	$(SECOND_TARGET) $(PY) -m pytest $(NUMERICS_TESTS)

# The compiled kernels with numba's bounds checks on (into a cache of their own: numba's
# cache does not key on the flag): a read past an array's end raises IndexError instead of
# returning garbage or crashing the interpreter once in a few runs. The edge sizes of every
# face (tests/test_edge_sizes.py) and the numerics subset; about 4 min on the CI machine.
test-boundscheck:
	NUMBA_BOUNDSCHECK=1 NUMBA_CACHE_DIR=.numba-boundscheck $(PY) -m pytest \
		tests/test_edge_sizes.py $(NUMERICS_TESTS)

# docs/reproduction.md, "The same figures on another machine": each preset's spread over 8 starts 1 um
# apart (and static without formation keeping), on this CPU's target and on the second.
spread:
	$(MAKE) spread-run SPREAD_OUT=out/spread/native
	$(SECOND_TARGET) $(MAKE) spread-run SPREAD_OUT=out/spread/second

spread-run:
	for s in static dynamic realistic; do \
	  $(VENV)/bin/dbb-gym reproduce $$s --out $(SPREAD_OUT)/$$s --quiet --spread 8; \
	done
	$(VENV)/bin/dbb-gym reproduce static --formation-gain 0 --quiet --spread 8 \
	  --out $(SPREAD_OUT)/static-no-formation

lint:
	$(VENV)/bin/ruff check dbb_gym tests agents examples

typecheck:
	$(VENV)/bin/mypy

# The documentation site (mkdocs.yml): every page and the API reference from the
# docstrings; strict, so a warning (a broken link, a parameter the signature lacks) fails.
docs:
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

docs-serve:
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

bench:
	$(VENV)/bin/dbb-gym bench

# numba's on-disk cache keys a kernel by its own file: after editing a module whose
# functions another module's kernel calls, that kernel still runs the old code until this.
clean-numba-cache:
	find dbb_gym -name '*.nbi' -delete -o -name '*.nbc' -delete

figures:
	$(VENV)/bin/dbb-gym observability --out docs/observability
	$(VENV)/bin/dbb-gym yaw-study --out docs/yaw
	$(VENV)/bin/dbb-gym observability --configurations 1 --deformation-max 0.89 \
		--rotation-max 0.67 --out docs/observability/paper-scale
	for s in static dynamic realistic; do \
		$(VENV)/bin/dbb-gym reproduce $$s --out docs/reproduce/$$s --quiet --spread 8; \
		$(VENV)/bin/dbb-gym reproduce $$s --out docs/reproduce/$$s-no-shield --no-shield --quiet; \
	done
	$(VENV)/bin/dbb-gym deadlocks --out docs/deadlocks --jobs 2
	$(VENV)/bin/dbb-gym deadlocks --out docs/deadlocks/validation --scenario-seed 2026 --jobs 2
	for s in 7 99; do \
		$(VENV)/bin/dbb-gym deadlocks --out docs/deadlocks/seed-$$s --scenario-seed $$s --jobs 2; \
	done
	$(VENV)/bin/dbb-gym online-id --out docs/online
	$(VENV)/bin/dbb-gym decentralised --out docs/decentralised --jobs 2 \
		--models agents/models/*parallel*/model.zip
	$(PY) agents/evaluate.py --out docs/evaluation/beyond --jobs 2 --beyond
	$(VENV)/bin/dbb-gym bench --json docs/bench.json --plot docs/bench.png

# docs/safety.md, "The certificate under attack": a census of the generator's traps (640
# episodes per row, each kind in turn) and cross-entropy searches (2,048 episodes each).
FALSIFY := $(VENV)/bin/dbb-gym falsify --out docs/safety/falsify --quiet
MODEL_ZIP := agents/models/DeformableTransport-v0__residual_ppo_dbb_shield__0__1797309218/model.zip
traps:
	for p in seeking pumping random fast-nominal; do for m in dbb grippers; do \
		$(FALSIFY) --method uniform --policy $$p --action-mode $$m --generations 10 \
			--population 64 --episode-seconds 60; \
	done; done
	$(FALSIFY) --method uniform --policy model --model $(MODEL_ZIP) --generations 10 \
		--population 64 --episode-seconds 60
	$(FALSIFY) --method uniform --policy seeking --online --generations 10 --population 64 \
		--episode-seconds 60
	for p in seeking fast-nominal; do \
		$(FALSIFY) --policy $$p --generations 32 --population 64 --episode-seconds 40; \
	done
	$(FALSIFY) --policy seeking --action-mode grippers --generations 32 --population 64 \
		--episode-seconds 40
	$(FALSIFY) --policy model --model $(MODEL_ZIP) --generations 32 --population 64 \
		--episode-seconds 40
	$(FALSIFY) --policy seeking --no-shield --generations 4 --population 64 \
		--episode-seconds 40
	$(VENV)/bin/dbb-gym falsify --table docs/safety/falsify

# docs/safety.md, "The certificate against the grasp" (issue 47): the grasp adversaries
# (squeeze, spread, shear, twist, swing, then a push at the obstacle; each candidate its
# own attack) on one obstacle on the route and on the generator's traps, in both action
# modes, on the PettingZoo faces' shields and on soft, heavy and random sheets (uniform
# censuses of 640 or 256 episodes, 60 s each); a cross-entropy search; the RL adversary,
# three seeds of PPO under the shield (200k steps, then 256 tasks each); the fast nominal
# controller on the same tasks, for its model error. ~30 min on 2 cores.
GRASP := $(VENV)/bin/dbb-gym falsify --out docs/safety/grasp --quiet --policy grasp \
	--method uniform --population 64 --episode-seconds 60
grasp-attacks:
	rm -rf docs/safety/grasp
	for m in dbb grippers; do \
		$(GRASP) --action-mode $$m --kinds on_route --generations 10; \
		$(GRASP) --action-mode $$m --generations 10; \
	done
	for f in parallel decentralised; do \
		$(GRASP) --action-mode grippers --face $$f --kinds on_route --generations 4; \
	done
	for s in soft heavy random; do \
		$(GRASP) --action-mode grippers --kinds on_route --generations 4 --material $$s; \
	done
	$(VENV)/bin/dbb-gym falsify --out docs/safety/grasp --quiet --policy grasp \
		--kinds on_route closing_gap chaser crossing --generations 32 --population 64 \
		--episode-seconds 40
	for s in 0 1 2; do \
		$(VENV)/bin/dbb-gym falsify --out docs/safety/grasp --quiet --adversary rl --seed $$s \
			--total-timesteps 200000 --kinds on_route closing_gap chaser crossing \
			--generations 4 --population 64 --episode-seconds 40; \
	done
	$(GRASP) --policy fast-nominal --kinds on_route --generations 4
	$(VENV)/bin/dbb-gym falsify --table docs/safety/grasp > docs/safety/grasp/table.md

# Ray RLlib in its own venv: the rllib extra pins gymnasium as RLlib does.
rllib-setup:
	python3 -m venv $(RLLIB_VENV)
	$(RLLIB_PY) $(call LOCKED,rllib) pip setuptools wheel
	$(RLLIB_PY) $(call LOCKED,rllib) torch==2.13.0
	$(RLLIB_PY) $(call LOCKED,rllib) --no-build-isolation -e ".[rllib,dev]"

test-rllib:
	$(RLLIB_PY) -m pytest -q tests/test_rllib.py

# BenchMARL in its own venv: benchmarl 1.5.2 pins torchrl<0.12 (the torchrl extra is newer)
# and needs torchvision, which PyPI's build cannot import beside the CPU torch 2.13.0: this
# venv takes the torch 2.14.1 / torchvision 0.29.1 pair from this machine's disk (the lock).
benchmarl-setup:
	python3 -m venv $(BENCHMARL_VENV)
	$(BENCHMARL_VENV)/bin/python $(call LOCKED,benchmarl) pip setuptools wheel
	$(BENCHMARL_VENV)/bin/python $(call LOCKED,benchmarl) torch torchvision
	$(BENCHMARL_VENV)/bin/python $(call LOCKED,benchmarl) --no-build-isolation \
		-e ".[benchmarl,dev]"

test-benchmarl:
	$(BENCHMARL_VENV)/bin/python -m pytest -q tests/test_benchmarl.py tests/test_torchrl_team.py

# docs/learning.md's BenchMARL tables: MAPPO and IPPO, three seeds each on 1M task steps
# (two runs at a time, ~30 min a pair on 2 cores), then the held-out evaluation beside the
# SB3 shared-parameter runs (runs/marl4m, the same budget: docs/learning.md's command) and
# the shipped policies.
benchmarl:
	mkdir -p runs
	for s in 0 1 2; do \
		for a in mappo ippo; do \
			$(BENCHMARL_VENV)/bin/python agents/train_benchmarl.py --algorithm $$a --seed $$s \
				--frames 1000000 --out runs/benchmarl > runs/benchmarl-$$a-$$s.log 2>&1 & \
		done; wait; \
	done
	mkdir -p docs/evaluation/benchmarl
	$(PY) agents/train_benchmarl.py --table runs/benchmarl > docs/evaluation/benchmarl/training.md
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl --jobs 2 --no-presets \
		--no-unshielded --marl-models runs/marl4m/*/model.zip runs/benchmarl/*/actor.pt2 \
		--policies "fast-nominal+shield" "ppo-dbb-residual(shield-trained 1M)+shield" \
		"ppo-shared-residual(shield-trained 4M)+shield" \
		"mappo-shared-residual(shield-trained 4M)+shield" \
		"ippo-shared-residual(shield-trained 4M)+shield"

# docs/learning.md's decentralised learner with the team's detections (issue 29, item 6):
# MAPPO correcting the box input of each gripper's row, every gripper seeing what any
# gripper senses; three seeds at once (~55 min on 2 cores), then the held-out tasks and a
# validation set beside the shipped centralised policy and the fast controller.
SENSING_RUN := --algorithm mappo --frames 1000000 --agent-sensing shared --residual-space box \
	--exp-name sensing --out runs/benchmarl-sensing
CENTRALISED_POLICY := ppo-dbb-residual(shield-trained 1M)
SENSING_POLICY := mappo-shared-residual-box-sensing(shield-trained 4M)
SENSING_POLICIES := "fast-nominal+shield" "$(CENTRALISED_POLICY)+shield" \
	"$(SENSING_POLICY)+shield"
# ... and all of them with the deadlock resolver in the shield (+deadlock), on the same
# two task streams, and a third (--scenario-seed 31) with and without it.
RESOLVER_POLICIES := "fast-nominal+shield+deadlock" "$(CENTRALISED_POLICY)+shield+deadlock" \
	"$(SENSING_POLICY)+shield+deadlock"
STREAM_POLICIES := "$(CENTRALISED_POLICY)+shield" "$(SENSING_POLICY)+shield" \
	"$(CENTRALISED_POLICY)+shield+deadlock" "$(SENSING_POLICY)+shield+deadlock"
benchmarl-sensing:
	mkdir -p runs
	for s in 0 1 2; do \
		$(BENCHMARL_VENV)/bin/python agents/train_benchmarl.py $(SENSING_RUN) --seed $$s \
			> runs/benchmarl-sensing-$$s.log 2>&1 & \
	done; wait
	mkdir -p docs/evaluation/benchmarl-sensing
	$(PY) agents/train_benchmarl.py --table runs/benchmarl-sensing \
		> docs/evaluation/benchmarl-sensing/training.md
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl-sensing --jobs 2 --no-presets \
		--no-unshielded --marl-models runs/benchmarl-sensing/*/actor.pt2 \
		--policies $(SENSING_POLICIES)
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl-sensing/validation --jobs 2 \
		--no-presets --no-unshielded --scenario-seed 2026 \
		--marl-models runs/benchmarl-sensing/*/actor.pt2 --policies $(SENSING_POLICIES)
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl-sensing/resolver --jobs 2 \
		--no-presets --no-unshielded --resolver \
		--marl-models runs/benchmarl-sensing/*/actor.pt2 --policies $(RESOLVER_POLICIES)
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl-sensing/resolver/validation \
		--jobs 2 --no-presets --no-unshielded --resolver --scenario-seed 2026 \
		--marl-models runs/benchmarl-sensing/*/actor.pt2 --policies $(RESOLVER_POLICIES)
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl-sensing/resolver/stream-31 \
		--jobs 2 --no-presets --no-unshielded --resolver --scenario-seed 31 \
		--marl-models runs/benchmarl-sensing/*/actor.pt2 \
		--policies $(STREAM_POLICIES)
	$(PY) agents/evaluate.py --out docs/evaluation/benchmarl-sensing/resolver/stream-31/scripted \
		--jobs 2 --no-presets --no-shipped --scenario-seed 31 \
		--policies "fast-nominal+shield" "fast-nominal+shield+deadlock"

# The throughput table of docs/ray.md: env steps/s in each summary.json.
rllib-speed:
	for r in 1 2; do \
		$(RLLIB_PY) agents/train_rllib.py --shield --iterations 3 --env-runners $$r \
			--out runs/speed --exp-name speed$$r; \
	done
	$(RLLIB_PY) agents/train_rllib.py --shield --iterations 3 --env-runners 2 \
		--envs-per-runner 8 --out runs/speed --exp-name speed2x8
	for n in 1 16; do \
		$(PY) agents/train.py --shield --total-timesteps 12288 --num-envs $$n \
			--out runs/speed --exp-name speed$$n --no-progress; \
	done
