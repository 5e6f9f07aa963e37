# The README's two commands. Both set up .venv from nothing but Python 3.11 and pip.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast setup clean

setup: $(STAMP)

# The pip that venv brings (22.3 or later with Python 3.11) installs the editable package: no upgrade first.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# The demo writes to results/demo/ (ignored by git): the committed results/ex61_delta3_rho1 is the
# shipped report, and a demo run on another machine (its timings, devices, versions) must not modify it.
demo: $(STAMP)
	$(BIN)/smojax sweep experiments/sweeps/ex61_delta3_rho1.toml --out results/demo/ex61_delta3_rho1 --resume

# The whole suite, the tests marked slow included, with the ten slowest named. Compiled programs are kept
# in .pytest_cache/d/xla (tests/conftest.py): a second run loads what the first compiled.
test: $(STAMP)
	$(BIN)/python -m pytest --durations=10

# The edit-test loop: every test but those marked slow (2 s of CPU or more, measured: compiled studies,
# CLI processes, multi-process runs, every shipped experiment), which `make test` runs too. About 440 of
# the 580 tests in about 1 min of wall time on 2 busy cores (67 s of CPU, a cold compilation cache).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

clean:
	rm -rf $(VENV) .pytest_cache
