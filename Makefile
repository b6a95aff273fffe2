# The two commands: `make demo` and `make test`. Each bootstraps .venv on its own.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: demo test bench soak setup clean

KERNEL_SRC := $(wildcard teleop/ik/kernel/*.cpp teleop/ik/kernel/*.hpp) teleop/ik/kernel/CMakeLists.txt

# The extras: dev (pytest, ...), robots (example-robot-data: the arms of `--robot NAME`, which the tests load) and
# physics (mujoco: the physics-simulated arm, teleop/physics.py, which its tests run).
# `pip install` builds the C++ kernel (about 1.5 min on 2 cores); when that build fails the package is
# installed without it (TELEOP_KERNEL=OFF) and runs on its numpy path, saying so once per run; `make test` then
# skips the kernel's tests and ends with one line saying so (tests/conftest.py). With TELEOP_REQUIRE_KERNEL=1
# (.ci/run) a failed kernel build stops here, and pytest refuses to run without the kernel.
$(STAMP): pyproject.toml $(KERNEL_SRC)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	@echo "installing teleop and building its C++ kernel (about 1.5 min on 2 cores)"
	$(BIN)/pip install --quiet -e ".[dev,robots,physics]" || { \
	  if [ -n "$$TELEOP_REQUIRE_KERNEL" ] && [ "$$TELEOP_REQUIRE_KERNEL" != 0 ]; then \
	    echo "teleop: the C++ kernel did not build and TELEOP_REQUIRE_KERNEL=$$TELEOP_REQUIRE_KERNEL: stopping" >&2; \
	    exit 1; fi; \
	  echo "teleop: the C++ kernel did not build; installing the numpy path only" >&2; \
	  SKBUILD_CMAKE_DEFINE=TELEOP_KERNEL=OFF $(BIN)/pip install --quiet -e ".[dev,robots,physics]"; }
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/teleop demo

test: $(STAMP)
	$(BIN)/python -m pytest

# The extra "bench" (pytracik, TRAC-IK's bindings) only for benchmarks: `make test` stays on [dev,robots,physics].
$(BENCH_STAMP): $(STAMP) pyproject.toml
	$(BIN)/pip install --quiet -e ".[dev,robots,physics,bench]"
	touch $(BENCH_STAMP)

bench: $(BENCH_STAMP)
	$(BIN)/teleop bench ik

# The long reliability variants (docs/RELIABILITY.md): a 10-minute hostile stream against `teleop run`
# and a 2-minute flood at 100 x the loop rate, every tick checked from the log. SOAK_S / SOAK_FLOOD_S
# override the lengths (seconds).
SOAK_S       ?= 600
SOAK_FLOOD_S ?= 120
soak: $(STAMP)
	TELEOP_SOAK_S=$(SOAK_S) TELEOP_SOAK_FLOOD_S=$(SOAK_FLOOD_S) $(BIN)/python -m pytest -q -s \
		tests/e2e/test_reliability.py -k "hostile or soak"
	TELEOP_SOAK_TICKS=1000000 $(BIN)/python -m pytest -q -s tests/unit/test_security_soak.py -k soak

clean:
	rm -rf $(VENV) logs
