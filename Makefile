# Every target sets up .venv on first use, so each works on a fresh machine.
PY := .venv/bin/python
VENV_STAMP := .venv/.installed

.PHONY: install pipeline test test-fast test-e2e lint format check bench clean

$(VENV_STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU wheel of torch (an unpinned torch would pull a multi-GB CUDA build).
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(VENV_STAMP)

install: $(VENV_STAMP)

pipeline: $(VENV_STAMP)
	.venv/bin/conla pipeline -c configs/local/pipeline.yaml

# pytest exits 5 when it collected no tests: that is a failure here.
test: $(VENV_STAMP)
	$(PY) -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; exit 1; fi; exit $$rc

test-fast: $(VENV_STAMP)
	$(PY) -m pytest -q -m "not slow"

test-e2e: $(VENV_STAMP)
	$(PY) -m pytest -q -m slow

lint: $(VENV_STAMP)
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

format: $(VENV_STAMP)
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

check: lint test

# Every CPU benchmark into one table: benchmarks/results.md (+ .json). `make bench ARGS=--quick` for a smoke run.
bench: $(VENV_STAMP)
	$(PY) -m benchmarks $(ARGS)

clean:
	rm -rf outputs sample_data mlflow.db .pytest_cache
