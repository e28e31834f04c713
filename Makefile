# Two commands do all set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench paper clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	# MAVProxy's declared dependencies pull a GUI stack; headless it needs only these.
	$(BIN)/pip install -q --no-deps mavproxy pyserial
	touch $(STAMP)

# The main job: `tiltquad sim` on the PX4 SITL ports and the ground-control demo flying it.
# The bytecode first, as pip would compile it: with PYTHONDONTWRITEBYTECODE set, every start
# would compile the sources again (0.1-0.15 s).
run: $(STAMP)
	$(BIN)/python -m compileall -q controller firmware_sim gcs_bridge tools
	MAVLINK20=1 $(BIN)/python -m tools.gcs_demo --start-sim

paper: $(STAMP)
	$(BIN)/tiltquad paper --out out/paper

test: $(STAMP)
	MAVLINK20=1 $(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/tiltquad bench

clean:
	rm -rf $(VENV) out
