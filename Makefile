# regolab: `make demo` runs the whole simulated chain, `make test` the test suite.
# Both set themselves up on a fresh machine (Debian's libusb for open3d, a .venv).
PY      := .venv/bin/python
STAMP   := .venv/.installed
ARGS    ?=

.PHONY: demo test test-all lint bench soak setup clean

setup: $(STAMP)

# set-up leaves no package caches behind (apt's archives, pip's wheels: about as much again as
# the venv), so that it fits on a nearly full disk
$(STAMP): pyproject.toml
	@dpkg -s libusb-1.0-0 >/dev/null 2>&1 || { \
	  echo "installing Debian's libusb-1.0-0 (open3d needs it at import)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; }
	@dpkg -s libzmq3-dev libmsgpack-dev gcc pkg-config >/dev/null 2>&1 || { \
	  echo "installing Debian's libzmq3-dev, libmsgpack-dev (the C client of the HIL protocol's test)"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libzmq3-dev libmsgpack-dev gcc pkg-config || { \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libzmq3-dev libmsgpack-dev gcc pkg-config; }; }
	@dpkg -s aravis-tools aravis-tools-cli gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config >/dev/null 2>&1 || { \
	  echo "installing Debian's Aravis (GigE Vision cameras, the fake camera) and what PyGObject builds against"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq aravis-tools aravis-tools-cli gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config || { \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq aravis-tools aravis-tools-cli gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config; }; }
	@dpkg -s openssh-server openssh-client iproute2 >/dev/null 2>&1 || { \
	  echo "installing Debian's openssh-server (tests/hosts: a second host in a network namespace)"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssh-server openssh-client iproute2 || { \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssh-server openssh-client iproute2; }; }
	@dpkg -s chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium (the report's test opens report.html headless)"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium || { \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }; }
	@apt-get clean 2>/dev/null || true
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --no-cache-dir --upgrade pip
	@# a venv made before open3d-cpu: the CUDA build's files out first (both install open3d/)
	@if [ "$$(uname -sm)" = "Linux x86_64" ] && $(PY) -m pip show open3d >/dev/null 2>&1; then \
	  $(PY) -m pip uninstall -y -q open3d; fi
	$(PY) -m pip install -q --no-cache-dir -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	.venv/bin/regolab launch launch/pel_scan.toml $(ARGS)

# two pytest-xdist workers (tests/conftest.py: the chain's runs and the motion tests one
# after another on one of them, the rest on both); TEST_WORKERS=0 runs in one process
TEST_WORKERS ?= 2
XDIST   = $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder)

test: $(STAMP)
	$(PY) -m pytest -q $(XDIST) $(ARGS)

# ruff (lint and format) and mypy over the whole tree; config in pyproject.toml
lint: $(STAMP)
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/mypy

test-all: $(STAMP)
	$(PY) -m pytest -q $(XDIST) --runslow $(ARGS)

bench: $(STAMP)
	@for b in tests/bench/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# every motion fault scenario 50 times under a CPU burner (tens of minutes; not in `make test`),
# then bursts on a latest topic (does the last message always arrive?)
soak: $(STAMP)
	$(PY) tests/soak/soak_motion.py $(ARGS)
	$(PY) tests/soak/soak_latest.py

clean:
	rm -rf out .pytest_cache
