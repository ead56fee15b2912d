# The two README commands: `make demo` (main job) and `make test` (test suite). Both bootstrap .venv from scratch.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO   ?= demo_out
FRAMES ?= 100

.PHONY: setup test demo benchmark clean

$(STAMP): requirements.txt setup.py
	@# open3d needs libusb-1.0.so.0 at import; install the Debian package when missing and we are root.
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null; \
	  else echo "warning: libusb-1.0-0 is missing (open3d needs it); install it with your package manager"; fi; \
	fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -U pip
	$(BIN)/python -m pip install -q -r requirements.txt
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# Demo: synthetic sequence -> ROS 2 bag -> register_node over DDS, replayed lock-step (offline mode: every cloud
# answered) -> metrics + trajectory PNG; then the live case: the same bag at its own rate (10 Hz) into a node with
# the default config (live mode: best-effort input, oldest queued frame dropped) -> frames answered and latency.
BACKEND ?= hd2reg
demo: $(STAMP)
	rm -rf $(DEMO)
	$(BIN)/hd2reg synth $(DEMO)/kitti --frames $(FRAMES) --seed 7 --sequence 00
	$(BIN)/hd2reg bag $(DEMO)/kitti/sequences/00 $(DEMO)/bag --storage mcap
	@echo "== lock-step replay (offline mode) =="
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-42} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_LOG_DIR=$(CURDIR)/$(DEMO)/ros_log \
	  $(BIN)/hd2reg replay $(DEMO)/bag --out $(DEMO)/node_$(BACKEND) --as-fast-as-processed --spawn-node \
	  --backend $(BACKEND) --params-file config/register_node.yaml
	@echo "== live replay: the bag at rate 1 into the default (live) config, Fast DDS profile for large clouds =="
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-42} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_LOG_DIR=$(CURDIR)/$(DEMO)/ros_log \
	  FASTRTPS_DEFAULT_PROFILES_FILE=$(CURDIR)/config/fastdds_large_clouds.xml \
	  $(BIN)/hd2reg replay $(DEMO)/bag --out $(DEMO)/node_$(BACKEND)_live --rate 1 --spawn-node \
	  --backend $(BACKEND) --params-file config/register_node.yaml

clean:
	rm -rf $(DEMO) build install log .pytest_cache

benchmark: $(STAMP)
	$(BIN)/hd2reg benchmark --out docs/BENCHMARKS.md --work results/benchmark $(if $(wildcard ../shared/data/real),--real-data ../shared/data/real)
