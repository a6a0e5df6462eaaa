# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The torch wheel pip installs before the project (any pip requirement or wheel file), e.g.
#   make test TORCH="torch==2.14.1"      (takes effect when the venv is built: make clean first)
TORCH  ?= torch==2.13.0

.PHONY: demo test venv bench docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# CPU torch first: a plain `torch` requirement would pull a multi-GB CUDA build.
	$(PY) -m pip install --quiet $(TORCH)
	# dev: pytest; distributed: Ray and Dask, whose executors the tests run on real local clusters;
	# docs: Sphinx, which tests/test_docs.py (and make docs) build the documentation with
	$(PY) -m pip install --quiet -e '.[dev,distributed,docs]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	MPLBACKEND=Agg $(PY) scripts/demo.py

test: $(STAMP)
	MPLBACKEND=Agg $(PY) -m pytest tests

bench: $(STAMP)
	MPLBACKEND=Agg $(PY) scripts/benchmark.py

# The documentation site (Sphinx; every warning is an error) in docs/_build/html.
docs: $(STAMP)
	MPLBACKEND=Agg $(VENV)/bin/sphinx-build -W --keep-going -b html docs docs/_build/html

clean:
	rm -rf $(VENV) build *.egg-info
