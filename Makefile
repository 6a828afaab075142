# Two commands set everything up on a fresh machine: `make serve` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
PIP     = $(PY) -m pip --disable-pip-version-check -q
HOST   ?= 127.0.0.1
PORT   ?= 8000
# pytest-xdist workers; CI machines have 2 cores.
JOBS   ?= 2
# PyTorch wheel index for the dev install, e.g. https://download.pytorch.org/whl/cpu: PyPI's
# Linux torch wheel is the CUDA build (several GB of CUDA libraries the CPU tests never load).
# Empty (the default): torch comes from the ordinary index like every other dependency.
TORCH_INDEX ?=

.PHONY: serve test test-docker test-browser test-ray test-k8s bench clean install-serve install-dev install-ray

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.serve-installed: pyproject.toml | $(VENV)/bin/python
	$(PIP) install -e ".[serve]"
	touch $@

$(VENV)/.dev-installed: pyproject.toml | $(VENV)/bin/python
	$(if $(TORCH_INDEX),$(PIP) install --index-url $(TORCH_INDEX) "$$(sed -n 's/^ *"\(torch==[^"]*\)".*/\1/p' pyproject.toml)")
	$(PIP) install -e ".[dev]"
	touch $@ $(VENV)/.serve-installed

$(VENV)/.ray-installed: pyproject.toml $(VENV)/.dev-installed
	$(PIP) install -e ".[dev,ray]"
	touch $@

install-serve: $(VENV)/.serve-installed
install-dev: $(VENV)/.dev-installed
install-ray: $(VENV)/.ray-installed

serve: $(VENV)/.serve-installed
	$(VENV)/bin/stereo-rcnn serve --host $(HOST) --port $(PORT)

test: $(VENV)/.dev-installed
	$(PY) -m pytest -q -n $(JOBS) --durations=15

# The Docker test builds a base image with debootstrap and the serving image (needs root).
test-docker: $(VENV)/.dev-installed
	$(PY) -m pytest -q -m docker -p no:xdist --durations=10 tests/docker

# The web page in Debian's chromium (apt packages chromium and chromium-driver; .ci/run installs them).
test-browser: $(VENV)/.dev-installed
	$(PY) -m pytest -q -m browser -p no:xdist --durations=10 tests/service/routers/test_browser.py

# Ray Serve and predict --ray on a real local Ray cluster (the `ray` extra; about 2 minutes).
test-ray: $(VENV)/.ray-installed
	$(PY) -m pytest -q -m ray -p no:xdist --durations=10 tests/ray

# docker/k8s rendered with `kubectl kustomize` (needs kubectl on PATH; no cluster).
test-k8s: $(VENV)/.dev-installed
	$(PY) -m pytest -q -m k8s -p no:xdist tests/k8s

bench: $(VENV)/.dev-installed
	$(PY) -m bench.run_all

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
