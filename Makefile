# Every target sets up .venv on first use, so each works on a fresh machine.
PY := .venv/bin/python
VENV_STAMP := .venv/.installed
# Exact versions of everything in .venv; pyproject.toml keeps the ranges. `make lock` rewrites it.
CONSTRAINTS := constraints.txt
# The CPU wheel of torch (an unpinned torch would pull a multi-GB CUDA build), installed before the
# rest so that nothing else picks a torch.
TORCH := torch==2.13.0
# Mesa 25's lavapipe (Vulkan on the CPU) for the simulator, unpacked from Debian's bookworm-backports
# into the project (the system's Mesa untouched); conla.sim.vulkan points VK_ICD_FILENAMES at it.
VULKAN_STAMP := .cache/vulkan/lvp_icd.json
SETUP := $(VENV_STAMP) $(VULKAN_STAMP)

.PHONY: install lerobot-writer lerobot-sample lock pipeline test test-fast test-e2e lint format check bench clean

# The [sim] extra's SAPIEN requires opencv-python, which writes its cv2/ over opencv-python-headless's
# (same version): the recipe removes it and puts the headless files back, so one cv2 remains, ours.
$(VENV_STAMP): pyproject.toml $(CONSTRAINTS)
	python3 -m venv .venv
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) --upgrade pip
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) $(TORCH)
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) -e '.[dev,sim]'
	$(PY) -m pip uninstall --quiet -y opencv-python
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) --force-reinstall --no-deps opencv-python-headless
	$(PY) -c "import cv2; cv2.VideoCapture; cv2.VideoWriter_fourcc"
	touch $(VENV_STAMP)

$(VULKAN_STAMP): tools/fetch_vulkan.sh
	tools/fetch_vulkan.sh .cache/vulkan

install: $(SETUP)

# The lerobot package's own dataset writer, which the LeRobot reader's tests write their datasets
# with. Its pins (torch<2.11, datasets<5, huggingface-hub<0.36) exclude conla's, so it has a venv of
# its own, at the exact versions in tests/data/lerobot-writer.txt (installed without resolving, after
# the same CPU torch).
LEROBOT_PY := .venv-lerobot/bin/python
LEROBOT_STAMP := .venv-lerobot/.installed
LEROBOT_REQS := tests/data/lerobot-writer.txt

$(LEROBOT_STAMP): $(LEROBOT_REQS)
	python3 -m venv .venv-lerobot
	$(LEROBOT_PY) -m pip install --quiet $(TORCH)
	$(LEROBOT_PY) -m pip install --quiet --no-deps -r $(LEROBOT_REQS)
	touch $(LEROBOT_STAMP)

lerobot-writer: $(LEROBOT_STAMP)

# A small LeRobot dataset (v3.0, AV1) in sample_data/lerobot, for configs/local/prepare_lerobot.yaml.
lerobot-sample: $(LEROBOT_STAMP)
	rm -rf sample_data/lerobot
	$(LEROBOT_PY) tests/data/lerobot_writer.py --sample sample_data/lerobot

# Takes the newest releases that pyproject.toml's ranges allow, in a throwaway venv, and pins them.
# Run it on purpose (to take a new Ray, say), then run `make test` and commit the diff.
# torch loses its local label (2.13.0+cpu -> 2.13.0) so the pin also fits a CUDA build of 2.13.0.
lock:
	set -e; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	python3 -m venv "$$tmp/venv"; \
	"$$tmp/venv/bin/python" -m pip install --quiet --upgrade pip; \
	"$$tmp/venv/bin/python" -m pip install --quiet $(TORCH); \
	"$$tmp/venv/bin/python" -m pip install --quiet -e '.[dev,sim]'; \
	{ \
	  echo "# Exact versions of every package that \`make install\` puts in .venv (torch, pip and the"; \
	  echo "# [dev] and [sim] extras included; conla itself not). pyproject.toml keeps the ranges; this file decides"; \
	  echo "# what CI installs, so a green run means the same thing twice."; \
	  echo "# Made by \`make lock\` on $$(date -u +%Y-%m-%d) with Python $$(python3 -c 'import platform; print(platform.python_version())'):"; \
	  echo "# a fresh venv, pip install $(TORCH), pip install -e '.[dev,sim]', pip freeze --all --exclude-editable."; \
	  echo "# Refreshed on purpose only: run \`make lock\`, then \`make test\`, and commit the diff."; \
	  "$$tmp/venv/bin/python" -m pip freeze --all --exclude-editable | sed 's/^\(torch==[^+]*\)+.*$$/\1/'; \
	} > "$$tmp/constraints.txt"; \
	mv "$$tmp/constraints.txt" $(CONSTRAINTS)

pipeline: $(SETUP)
	.venv/bin/conla pipeline -c configs/local/pipeline.yaml $(ARGS)

# pytest exits 5 when it collected no tests: that is a failure here.
test: $(SETUP) $(LEROBOT_STAMP)
	$(PY) -m pytest -q --durations=30; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; exit 1; fi; exit $$rc

test-fast: $(SETUP) $(LEROBOT_STAMP)
	$(PY) -m pytest -q -m "not slow"

test-e2e: $(SETUP) $(LEROBOT_STAMP)
	$(PY) -m pytest -q -m slow

lint: $(VENV_STAMP)
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

format: $(VENV_STAMP)
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

check: lint test

# Every CPU benchmark into one table: benchmarks/results.md (+ .json). `make bench ARGS=--quick` for a smoke run.
bench: $(SETUP)
	$(PY) -m benchmarks $(ARGS)

clean:
	rm -rf outputs sample_data mlflow.db .pytest_cache .cache/vulkan
