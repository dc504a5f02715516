# shield-data: `make demo` runs the whole pipeline on the embedded default; `make test` runs the test suite.
# Both create .venv (Python 3.12) and install the locked dependencies (requirements.lock) first if needed.
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: setup lock demo test bench lint clean
setup:
	@bash scripts/bootstrap.sh

# Refresh requirements.lock (the whole resolved dependency set every install uses); run make test after it.
lock:
	bash scripts/lock.sh

demo: setup
	$(VENV)/bin/shield-data demo $(if $(OUT),--out $(OUT))

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/sim_speed.py

lint: setup
	$(VENV)/bin/ruff check shield_data tests benchmarks

clean:
	rm -rf demo_out .pytest_cache
