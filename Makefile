# One-command set-up, training and tests.  Everything lands in .venv/ and ros_ws/{build,install,log}/.
PYTHON    ?= python3.11
VENV      ?= .venv
VPY       := $(VENV)/bin/python
ENV       ?= CartPole-v1
SEED      ?= 0
EPISODES  ?=
OUT       ?= runs/$(ENV)-seed$(SEED)-$(shell date +%Y%m%d-%H%M%S)
DOMAIN    ?=
SAMPLER_PARAMS ?=
# PLANT=gym|emulator; BRIDGE= is its old name, still taken (with a one-line note)
BRIDGE    ?=
PLANT     ?= $(or $(BRIDGE),gym)
ifneq ($(BRIDGE),)
$(warning BRIDGE= is deprecated: use PLANT=$(BRIDGE))
endif
TRANSPORT ?= ros2
BATCH     ?=
WORKERS   ?=
RESTART   ?= 1
PLANT_PARAMS ?=
POLICY_PARAMS ?=
TEST_EPISODES ?=
PLANT_CMD ?=
RANDOMIZE ?=
INIT      ?=
RECORD    ?= 1
STORAGE   ?= mcap
RECORD_STEPS ?= 1
BAG       ?=
BAGS      ?=
SEEDS     ?=
PYTEST_ARGS ?=
TEST_WORKERS ?= 2

WS_SOURCES := $(shell find ros_ws/src -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null)
DEPS_STAMP := $(VENV)/.deps-installed
BUILD_STAMP := ros_ws/install/.colcon-built

.PHONY: setup train test check lint params-doc bench bench-workers report compare reeval recover clean study export evaluate rig-study ceiling deploy

# Commands that import the project's packages run in the sourced colcon workspace.
WS := . ros_ws/install/setup.sh &&

setup: $(BUILD_STAMP)

$(DEPS_STAMP): requirements.txt constraints.txt
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt
	@touch $@

$(BUILD_STAMP): $(DEPS_STAMP) $(WS_SOURCES)
	cd ros_ws && PATH=$(abspath $(VENV))/bin:$$PATH $(abspath $(VENV))/bin/colcon \
	    --log-base log build --build-base build --install-base install --event-handlers console_cohesion- summary-
	@touch $@

# TRANSPORT=ros2: the node graph (PLANT=gym|emulator, or PLANT_CMD="your plant's command";
# BATCH= episodes per plant round; empty: auto, snn_mh_launch.tables AUTO_BATCH for gym, 1 for
# the real-time emulator); TRANSPORT=inprocess: the same cores in one process, no ROS (BATCH=
# episodes at once; empty: 1; POLICY_PARAMS: hidden_neurons, hidden_skip only).  INIT=<run folder>: warm start, every chain at that run's best
# theta (docs/model.md#warm-start).  EPISODES= empty: the sampler's `episodes` default.
# The front doors (ros2 run snn_mh_launch train|evaluate|deploy) exit with the codes of
# docs/faults.md and name the code in their last line; make itself then ends with its exit 2.
LAUNCH = $(WS) ros_ws/install/snn_mh_launch/lib/snn_mh_launch
train: setup
ifeq ($(TRANSPORT),inprocess)
	$(call RUN_TOOL_OF,snn_mh_core,train_inprocess) --env $(ENV) --seed $(SEED) $(if $(EPISODES),--episodes $(EPISODES)) \
	    --out $(OUT) $(if $(BATCH),--batch-size $(BATCH)) $(if $(RANDOMIZE),--randomize '$(RANDOMIZE)') \
	    $(if $(INIT),--init $(INIT)) $(SAMPLER_PARAMS) $(POLICY_PARAMS) $(if $(TEST_EPISODES),test_episodes:=$(TEST_EPISODES))
else ifeq ($(TRANSPORT),ros2)
	$(LAUNCH)/train --env $(ENV) --seed '$(SEED)' $(if $(EPISODES),--episodes '$(EPISODES)') --out $(OUT) \
	    --record '$(RECORD)' --storage '$(STORAGE)' --record-steps '$(RECORD_STEPS)' --plant '$(PLANT)' --batch '$(or $(BATCH),auto)' \
	    $(if $(DOMAIN),--domain-id '$(DOMAIN)') $(foreach p,$(SAMPLER_PARAMS),--sampler-param $(p)) \
	    $(if $(TEST_EPISODES),--sampler-param test_episodes:=$(TEST_EPISODES)) \
	    $(if $(INIT),--sampler-param init_from:=$(abspath $(INIT))) \
	    $(foreach p,$(PLANT_PARAMS),--plant-param $(p)) $(foreach p,$(POLICY_PARAMS),--policy-param $(p)) \
	    $(if $(WORKERS),--workers '$(WORKERS)') \
	    --restart '$(RESTART)' $(if $(PLANT_CMD),--plant-cmd '$(PLANT_CMD)') \
	    $(if $(RANDOMIZE),--randomize '$(RANDOMIZE)')
else
	@echo "TRANSPORT must be ros2 or inprocess, not $(TRANSPORT)" >&2; exit 2
endif

# Tools on bags (BAG=<run folder>/bag): rebuild the report, compare runs, re-run the best
# parameters on seeds (SEEDS=FIRST:STOP, default the 100 test seeds), repair a killed bag.
RUN_TOOL_OF = . ros_ws/install/setup.sh && ros_ws/install/$(1)/lib/$(1)/$(2)
RUN_TOOL = $(call RUN_TOOL_OF,snn_mh_bag,$(1))
report: setup
	$(call RUN_TOOL,bag_report) $(BAG)
compare: setup
	$(call RUN_TOOL,bag_compare) $(BAGS) --out $(or $(OUT_PNG),compare.png)
reeval: setup
	$(call RUN_TOOL,bag_reeval) $(BAG) $(if $(SEEDS),--seeds $(SEEDS))
recover: setup
	$(call RUN_TOOL,bag_recover) $(BAG)

# NIR export of a run's best parameters (docs/nir.md): make export RUN=<run folder> -> <run>/policy.nir
RUN       ?=
export: setup
	@test -n "$(RUN)" || { echo "make export needs RUN=<run folder>" >&2; exit 2; }
	$(call RUN_TOOL_OF,snn_mh_core,export_nir) $(RUN)

# Deploy a run's best_params.json through the graph (docs/deploy.md): plant + snn_policy
# (params_file) + evaluator on the test seeds -> <run>/evaluation.{json,png}.
#   make evaluate RUN=<run folder> [PLANT=emulator] [EPISODES=N]   (N: default the run's
#   test_episodes; 0 = until Ctrl-C, then uptime and falls) [BATCH=B] [PLANT_PARAMS=...]
#   [HOLD_S=600: a hold, episodes of up to 600 s of plant time (default 10 of them): falls, MTBF]
HOLD_S    ?=
evaluate: setup
	@test -n "$(RUN)" || { echo "make evaluate needs RUN=<run folder>" >&2; exit 2; }
	$(LAUNCH)/evaluate --run $(RUN) --plant '$(PLANT)' \
	    $(if $(EPISODES),--episodes '$(EPISODES)') $(if $(BATCH),--batch '$(BATCH)') \
	    $(if $(HOLD_S),--hold-s '$(HOLD_S)') \
	    $(if $(DOMAIN),--domain-id $(DOMAIN)) $(foreach p,$(PLANT_PARAMS),--plant-param $(p))

# Drive a robot with a run's controller (docs/deploy.md): snn_controller_node (the network of
# RUN: a run folder, its best_params.json or a policy.nir) on the robot-mode rig emulator
# (ROBOT=rig) or a real robot's topics (ROBOT=none), and a bag -> <run>/deploy.json
#   make deploy RUN=<run> [DURATION=60 (s; 0 = until Ctrl-C)] [ROBOT=rig|none]
#     [RIG_PARAMS="name:=value ..."] [CONTROLLER_PARAMS="name:=value ..."]
DURATION  ?= 60
ROBOT     ?= rig
RIG_PARAMS ?=
CONTROLLER_PARAMS ?=
deploy: setup
	@test -n "$(RUN)" || { echo "make deploy needs RUN=<run folder>" >&2; exit 2; }
	$(LAUNCH)/deploy --run $(RUN) --duration '$(DURATION)' --robot '$(ROBOT)' \
	    $(if $(DOMAIN),--domain-id $(DOMAIN)) $(foreach p,$(RIG_PARAMS),--rig-param $(p)) \
	    $(foreach p,$(CONTROLLER_PARAMS),--controller-param $(p))

# Everything CI checks: lint, then every test (real processes over DDS included): most of
# them on TEST_WORKERS pytest-xdist workers (disjoint domain ids),
# then the timing-sensitive ones alone (`solo`, tests/conftest.py).  Both passes always run;
# "no test selected" (exit 5, e.g. a PYTEST_ARGS -k that only one pass matches) is no failure.
test: setup lint
	@rc=0; \
	$(WS) $(VPY) -m pytest tests -m "not solo" -n $(TEST_WORKERS) $(PYTEST_ARGS) \
	    || rc=$$?; [ $$rc -eq 5 ] && rc=0; \
	$(WS) $(VPY) -m pytest tests -m solo $(PYTEST_ARGS) || { s=$$?; [ $$s -eq 5 ] || rc=$$s; }; \
	exit $$rc

# The edit loop: lint and the unit tests only (no DDS, no node processes).
check: setup lint
	$(WS) $(VPY) -m pytest tests/unit -q $(PYTEST_ARGS)

lint: $(DEPS_STAMP)
	$(VPY) -m ruff check .

# docs/parameters.md and config/<package>.yaml: every node's parameters, from the config dataclasses.
params-doc: setup
	$(WS) $(VPY) tools/param_table.py --out docs/parameters.md --yaml ros_ws/src

# Speed of the ROS graph against the in-process core (not part of `make test`): bench/results.{json,md}
bench: setup
	$(WS) $(VPY) tools/bench.py --out bench

# Throughput with 1, 2 and 4 worker pairs (same work, same episode log): bench/workers.{json,md}
bench-workers: setup
	$(WS) $(VPY) tools/bench_workers.py --out bench

clean:
	rm -rf ros_ws/build ros_ws/install ros_ws/log

# Sample-efficiency study (issue #6; not part of `make test`): docs/results.{md,json}, docs/img/study_*.png.
# Optional env .venv-study (requirements.txt + requirements-study.txt: torch CPU, SB3, cma).
# Subsets: make study STUDY_ARGS="--seeds 5 --dqn-seeds 2 --envs CartPole-v1 --methods mh_default cmaes"
STUDY_VENV ?= .venv-study
STUDY_ARGS ?=
STUDY_NICE ?= 10
STUDY_STAMP := $(STUDY_VENV)/.deps-installed
$(STUDY_STAMP): requirements.txt requirements-study.txt constraints.txt
	@test -x $(STUDY_VENV)/bin/python || $(PYTHON) -m venv $(STUDY_VENV)
	$(STUDY_VENV)/bin/python -m pip install --quiet --disable-pip-version-check \
	    -r requirements.txt -r requirements-study.txt -c constraints.txt
	@touch $@
study: $(STUDY_STAMP) setup
	$(WS) nice -n $(STUDY_NICE) $(STUDY_VENV)/bin/python tools/study.py --out docs $(STUDY_ARGS)

# How far the SNN goes whatever the budget (issue #25; not part of `make test`): docs/ceiling.{md,json}.
# CMA-ES without validation, up to ~150x the study's budget; quick look: CEILING_ARGS="--out /tmp/ceiling --max-episodes 1600".
CEILING_ARGS ?=
ceiling: setup
	$(WS) nice -n $(STUDY_NICE) $(VPY) tools/ceiling.py --out docs $(CEILING_ARGS)

# From simulator to rig (issue #21; not part of `make test`): docs/rig.{md,json}, docs/img/rig_study.png.
# In-process: gym-trained and randomised-trained controllers on the rig emulator's model in lockstep.
# Subsets: make rig-study RIG_STUDY_ARGS="--seeds 3 --hold-episodes 0 --chip-seeds ''"
RIG_STUDY_ARGS ?=
rig-study: setup
	$(WS) nice -n $(STUDY_NICE) $(VPY) tools/rig_study.py --out docs $(RIG_STUDY_ARGS)

# Docker (issue #35; docs/distributed.md#docker): the image, and a training as containers.
#   make docker-train WORKERS=4 SEED=0 [OUT=...] [EPISODES=...] [SAMPLER_PARAMS=...] ...
# docker-engine: installs docker.io/docker-compose/mmdebstrap when missing, starts dockerd when
# none runs (root); docker-base: DOCKER_BASE, built from Debian's packages (snn-mh-base:bookworm)
# or pulled (ros:jazzy-ros-base); docker-image: the wheelhouse on the host, then an offline build.
DOCKER_BASE  ?= snn-mh-base:bookworm
DOCKER_IMAGE ?= snn-mh:latest
DOCKER_SUBNET ?=
.PHONY: docker-engine docker-base docker-image docker-train bench-docker bench-sampler
docker-engine:
	@docker/engine.sh
docker-base: docker-engine
	@docker/base.sh $(DOCKER_BASE)
docker-image: docker-base $(DEPS_STAMP)
	@docker/image.sh $(VPY) $(DOCKER_BASE) $(DOCKER_IMAGE)
docker-train: docker-image setup
	$(LAUNCH)/docker_train --image '$(DOCKER_IMAGE)' --env $(ENV) --seed '$(SEED)' \
	    $(if $(EPISODES),--episodes '$(EPISODES)') --out $(OUT) --workers '$(or $(WORKERS),1)' \
	    --record '$(RECORD)' --storage '$(STORAGE)' --record-steps '$(RECORD_STEPS)' --plant '$(PLANT)' \
	    --batch '$(or $(BATCH),auto)' $(if $(DOMAIN),--domain-id '$(DOMAIN)') \
	    $(if $(DOCKER_SUBNET),--subnet '$(DOCKER_SUBNET)') $(foreach p,$(SAMPLER_PARAMS),--sampler-param $(p)) \
	    $(if $(TEST_EPISODES),--sampler-param test_episodes:=$(TEST_EPISODES)) \
	    $(foreach p,$(PLANT_PARAMS),--plant-param $(p)) $(foreach p,$(POLICY_PARAMS),--policy-param $(p)) \
	    $(if $(RANDOMIZE),--randomize '$(RANDOMIZE)')

# Measured figures of docs/distributed.md (not part of `make test`): bench/docker.{json,md} (the
# image from nothing: time, size) and bench/sampler.{json,md} (one sampler's cost; where it saturates).
bench-docker: docker-engine setup
	$(WS) $(VPY) tools/bench_docker.py --out bench
bench-sampler: setup
	$(WS) $(VPY) tools/bench_sampler.py --out bench
