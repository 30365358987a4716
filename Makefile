# den3d — the two commands users need: `make serve` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
HOST   ?= 127.0.0.1
PORT   ?= 8000

.PHONY: serve test lint venv clean

# The venv stamp depends on every pyproject.toml so a changed dependency list re-installs.
$(VENV)/.installed: pyproject.toml clients/python/pyproject.toml clients/ros/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# torch first and pinned: a CPU wheel sits on local disk; an unpinned torch pulls CUDA.
	$(PIP) install --quiet torch==2.13.0
	# the light client (den3d-client, clients/python): service.cli.client is built on it
	$(PIP) install --quiet -e clients/python
	# den3d-ros (clients/ros): the ROS bridge and its decoding, which tests/examples import
	$(PIP) install --quiet -e clients/ros
	# bench + eval: tooling/ (den3d bench|loadtest|evaluate) and its tests; the image has neither.
	# otel: the optional tracing (off unless DEN3D_OTEL_ENABLED=true), so its tests run.
	$(PIP) install --quiet -e '.[dev,bench,eval,otel]'
	touch $@

venv: $(VENV)/.installed

serve: venv
	mkdir -p var
	DEN3D_DATABASE_URL=$${DEN3D_DATABASE_URL:-sqlite:///./var/den3d.db} \
	  $(VENV)/bin/den3d serve --host $(HOST) --port $(PORT)

test: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/pytest $(PYTEST_ARGS)

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) var .pytest_cache .mypy_cache .ruff_cache
