# BEVerse Studio: `make demo` sets up (.venv, only if needed) and runs the studio; `make test` runs the tests.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
DEVKIT := $(VENV)/.devkit-stamp

.PHONY: setup devkit demo test test-fast clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0   # the local CPU build; plain `torch` would pull a multi-GB CUDA build
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# Optional official nuScenes devkit (its numpy<2 pin conflicts, so --no-deps plus what it really needs).
$(DEVKIT): $(STAMP)
	$(PY) -m pip install -q --no-deps nuscenes-devkit==1.2.0
	$(PY) -m pip install -q pyquaternion cachetools matplotlib descartes scikit-learn
	touch $(DEVKIT)

devkit: $(DEVKIT)

demo: setup
	$(PY) -m beverse serve

test: setup
	$(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
