# BEVerse Studio: `make demo` sets up (.venv, only if needed) and runs the studio; `make test` runs the tests.
# Installs come from the committed locks (requirements.lock, requirements-devkit.lock); `make lock` refreshes them.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
DEVKIT := $(VENV)/.devkit-stamp
LOCK   := requirements.lock
DEVKIT_LOCK := requirements-devkit.lock
TORCH  := torch==2.13.0
LOCKVENV := .lock-venv

.PHONY: setup devkit demo test test-fast lock clean

# torch first, explicitly: the local CPU build (plain `torch` would pull a multi-GB CUDA build); then the exact
# versions of everything else from the lock; then the project itself without resolving anything again.
$(STAMP): pyproject.toml $(LOCK)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -r $(LOCK)
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

setup: $(STAMP)

# Optional official nuScenes devkit (its numpy<2 pin conflicts, so --no-deps plus what it really needs, locked).
$(DEVKIT): $(STAMP) $(DEVKIT_LOCK)
	$(PY) -m pip install -q --no-deps -r $(DEVKIT_LOCK)
	touch $(DEVKIT)

devkit: $(DEVKIT)

demo: setup
	$(PY) -m beverse serve

test: setup
	$(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

# Resolve pyproject.toml's ranges afresh in a scratch venv and write the exact versions it got.
lock:
	rm -rf $(LOCKVENV)
	$(PYTHON) -m venv $(LOCKVENV)
	$(LOCKVENV)/bin/pip install -q $(TORCH)
	$(LOCKVENV)/bin/pip install -q '.[test]'
	$(LOCKVENV)/bin/pip freeze --exclude-editable | grep -v -i '^beverse-studio' > $(LOCKVENV)/base.txt
	{ echo "# Exact versions the tests pass with (pip freeze of a fresh resolve of pyproject.toml). 'make lock' rewrites it."; \
	  echo "# torch is the CPU build, installed explicitly by 'make setup' before this file."; \
	  sed -E 's/^torch==([0-9.]+)\+cpu$$/torch==\1/' $(LOCKVENV)/base.txt; } > $(LOCK)
	$(LOCKVENV)/bin/pip install -q --no-deps nuscenes-devkit==1.2.0
	$(LOCKVENV)/bin/pip install -q pyquaternion cachetools matplotlib descartes scikit-learn
	$(LOCKVENV)/bin/pip freeze --exclude-editable | grep -v -i '^beverse-studio' > $(LOCKVENV)/all.txt
	{ echo "# Optional nuScenes devkit and what it needs beside requirements.lock (installed --no-deps). 'make lock' rewrites it."; \
	  grep -v -x -F -f $(LOCKVENV)/base.txt $(LOCKVENV)/all.txt; } > $(DEVKIT_LOCK)
	rm -rf $(LOCKVENV)

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
