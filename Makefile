# One-command set-up, training and tests.  Everything lands in .venv/ and ros_ws/{build,install,log}/.
PYTHON    ?= python3.11
VENV      ?= .venv
VPY       := $(VENV)/bin/python
ENV       ?= CartPole-v1
SEED      ?= 0
EPISODES  ?= 400
OUT       ?= runs/$(ENV)-seed$(SEED)-$(shell date +%Y%m%d-%H%M%S)
DOMAIN    ?=
SAMPLER_PARAMS ?=
PYTEST_ARGS ?=

WS_SOURCES := $(shell find ros_ws/src -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null)
DEPS_STAMP := $(VENV)/.deps-installed
BUILD_STAMP := ros_ws/install/.colcon-built

.PHONY: setup train test clean

setup: $(BUILD_STAMP)

$(DEPS_STAMP): requirements.txt constraints.txt
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt
	@touch $@

$(BUILD_STAMP): $(DEPS_STAMP) $(WS_SOURCES)
	cd ros_ws && PATH=$(abspath $(VENV))/bin:$$PATH $(abspath $(VENV))/bin/colcon \
	    --log-base log build --build-base build --install-base install --event-handlers console_cohesion- summary-
	@touch $@

train: setup
	$(VPY) tools/train_graph.py --env $(ENV) --seed $(SEED) --episodes $(EPISODES) --out $(OUT) \
	    $(if $(DOMAIN),--domain-id $(DOMAIN)) $(foreach p,$(SAMPLER_PARAMS),--sampler-param $(p))

test: setup
	$(VPY) -m pytest tests $(PYTEST_ARGS)

clean:
	rm -rf ros_ws/build ros_ws/install ros_ws/log
