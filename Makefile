# The habits everyone shares: make run, make test, make lint, make bench.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
EXTRAS ?=
# e.g. `make install EXTRAS=s3` adds boto3 for an s3:// artifact store (the Dockerfile does).

.PHONY: run test lint bench services browser gl install install-dev clean

$(VENV)/.installed: pyproject.toml client/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# torch first, pinned to the CPU build, so pip never pulls a multi-GB CUDA build.
	$(PIP) install --quiet torch==2.13.0
	# the Python client first: the server depends on it and it lives in this repository.
	$(PIP) install --quiet -e ./client
	$(PIP) install --quiet -e .$(if $(EXTRAS),[$(EXTRAS)])
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(PIP) install --quiet -e '.[dev]'
	touch $@

install: $(VENV)/.installed

install-dev: $(VENV)/.installed-dev

run: install
	$(VENV)/bin/bcserve up

services:
	./scripts/services.sh

# The browser tests drive Debian's Chromium (Playwright's own browser download is not used).
CHROMIUM := /usr/bin/chromium
$(CHROMIUM):
	DEBIAN_FRONTEND=noninteractive apt-get update -qq
	DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium fonts-liberation < /dev/null

browser: $(CHROMIUM)

# The pixel envs render headless through EGL: Mesa's software rasteriser where there is no GPU.
gl:
	@ldconfig -p | grep -q libEGL_mesa || { DEBIAN_FRONTEND=noninteractive apt-get update -qq \
	  && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
	  libegl1 libegl-mesa0 libgl1-mesa-dri < /dev/null; }

test: install-dev services browser gl
	$(PY) -m pytest --durations=25

lint: install-dev
	$(VENV)/bin/ruff check learning app worker tests benchmarks client
	$(VENV)/bin/mypy

bench: install
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/predict_latency.py
	$(PY) benchmarks/rollout_throughput.py
	$(PY) benchmarks/ingest.py
	$(PY) benchmarks/learning_quality.py
	$(PY) benchmarks/load.py

clean:
	rm -rf $(VENV) var .pytest_cache .mypy_cache .ruff_cache
