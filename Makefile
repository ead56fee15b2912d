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

demo: $(STAMP)
	rm -rf $(DEMO)
	$(BIN)/hd2reg synth $(DEMO)/kitti --frames $(FRAMES) --seed 7 --sequence 00
	$(BIN)/hd2reg bag $(DEMO)/kitti/sequences/00 $(DEMO)/bag --storage mcap
	$(BIN)/hd2reg odometry $(DEMO)/bag --out $(DEMO)/odometry_fpfh --backend fpfh

clean:
	rm -rf $(DEMO) build install log .pytest_cache

benchmark: $(STAMP)
	$(BIN)/python -m pip install -q -r requirements-bench.txt
	$(BIN)/hd2reg benchmark --out docs/BENCHMARKS.md --work results/benchmark
