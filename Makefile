# make demo / make test: each creates .venv when missing and installs the project (editable) with
# constraints.txt, which pins torch to the CPU build this project's machines hold on disk.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo demo-rgbd install clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

demo: $(STAMP)
	$(BIN)/fusion-adapter demo

demo-rgbd: $(STAMP)
	$(BIN)/fusion-adapter demo --recipe adapters/tomp_tiny-depth-camouflage.toml --out demo-rgbd-output

clean:
	rm -rf $(VENV) demo-output demo-rgbd-output .pytest_cache
