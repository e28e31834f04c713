# Two commands do all set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-python bench paper clean

# Install, then compile every kernel into numba's cache once, so that no start has to.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	# MAVProxy's declared dependencies pull a GUI stack; headless it needs only these.
	$(BIN)/pip install -q --no-deps mavproxy pyserial
	$(BIN)/tiltquad compile
	touch $(STAMP)

# The main job: `tiltquad sim` on the PX4 SITL ports and the ground-control demo flying it.
# The bytecode first, as pip would compile it: with PYTHONDONTWRITEBYTECODE set, every start
# would compile the sources again.
run: $(STAMP)
	$(BIN)/python -m compileall -q controller firmware_sim gcs_bridge tools
	MAVLINK20=1 $(BIN)/python -m tools.gcs_demo --start-sim

# The kernels first (quick when the cache is current): numba would otherwise compile them in
# every test process that meets them. One pytest-xdist worker per CPU; the tests marked serial
# share one worker, one after another (tests/conftest.py).
PYTEST_PARALLEL := -n auto --dist loadgroup
test: $(STAMP)
	$(BIN)/tiltquad compile
	MAVLINK20=1 $(BIN)/python -m pytest -q $(PYTEST_PARALLEL)

# The same suite with numba off: the kernels run as the plain Python they are written in.
test-python: $(STAMP)
	NUMBA_DISABLE_JIT=1 MAVLINK20=1 $(BIN)/python -m pytest -q $(PYTEST_PARALLEL)

bench: $(STAMP)
	$(BIN)/tiltquad bench --markdown

paper: $(STAMP)
	$(BIN)/tiltquad paper --out out/paper

clean:
	rm -rf $(VENV) out
