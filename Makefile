# One target per habit. `make demo` and `make test` do all set-up on a fresh machine.
VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
# The store every target uses: COMBOU_HOME when set (as for `combou` itself), else ./.combou here.
COMBOU_HOME ?= $(CURDIR)/.combou

.PHONY: install demo test test-suite wheel-check bench bench-d3rlpy topology lint clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch 2.13.0 (a bare `torch` requirement would pull a multi-GB CUDA build).
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test,dask]"
	touch $(STAMP)

install: $(STAMP)

# The smoke grid (hopper, all five variants) on embedded Prefect + MLflow, then the report. The smoke
# profile (3 epochs x 50 steps) checks that everything runs; its scores are not results.
demo: install
	@echo "make demo: the store is $(COMBOU_HOME) (set COMBOU_HOME to use another)"
	COMBOU_HOME=$(COMBOU_HOME) OMP_NUM_THREADS=1 $(VENV)/bin/combou grid --envs hopper --variants all --seeds 0 --profile smoke --name demo
	COMBOU_HOME=$(COMBOU_HOME) $(VENV)/bin/combou report --name demo
	@echo
	@echo "Wrote to $(COMBOU_HOME): artifacts in artifacts/, the report in reports/demo/report.md"
	@echo "Browse the runs: COMBOU_HOME=$(COMBOU_HOME) $(VENV)/bin/combou ui --name demo --open   (it prints the runs table's URL)"

# One test file per worker process (--dist loadfile: a module's fixtures, e.g. the signal chains' shared
# reference run, are built once), as many workers as cores up to 4. Most of the suite's time is
# launches (interpreter, Prefect, MLflow start-up) that one process ran one after another.
# Beside it, the wheel check: the wheel built, installed in a clean venv outside the checkout, and a
# smoke run from there (.ci/wheel_check.sh). The two run at once (the check is mostly pip unpacking),
# each one's output printed as a block when it ends (--output-sync).
test: install
	$(MAKE) --no-print-directory -j2 --output-sync=target test-suite wheel-check

test-suite: install
	OMP_NUM_THREADS=1 $(VENV)/bin/pytest -q --durations=15 -n auto --maxprocesses=4 --dist loadfile

wheel-check: install
	PY=$(PY) bash .ci/wheel_check.sh

export OMP_WAIT_POLICY := PASSIVE

bench: install
	$(PY) bench/combo_step.py
	$(PY) bench/dynamics.py
	$(PY) bench/memory.py
	OMP_NUM_THREADS=1 $(PY) bench/overhead.py

# d3rlpy 1.1.1 in its own venv (bench/.venv-d3rlpy; never a project dependency), raced A/B/A/B.
bench-d3rlpy: install
	bash bench/setup_d3rlpy.sh
	$(PY) bench/compare_d3rlpy.py

# MLflow, Prefect and a 2-worker Dask cluster on 127.0.0.1 until Ctrl-C (docker/README.md).
topology: install
	$(PY) -m flows.topology --root $(COMBOU_HOME)/topology

clean:
	rm -rf $(VENV) .combou
