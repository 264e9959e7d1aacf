# make demo / make test: each creates .venv when missing and installs the project (editable) with
# constraints.txt, which pins torch to the CPU build this project's machines hold on disk. The demos write under
# runs/ (ignored by git): runs/demo and runs/demo-rgbd.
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

# The second pass reruns the tests of every precision path as on an AVX2-only CPU (no AVX-512, no AMX), whatever
# CPU this is: ATen's kernels dispatched at AVX2, oneDNN capped at AVX2, no CPU counted as fast in bf16.
PORTABLE_ENV := ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 FUSION_ADAPTER_CPU_FAST=none
PORTABLE_TESTS := tests/test_precision.py tests/test_adapter.py tests/test_attach.py tests/test_train.py

test: $(STAMP)
	$(BIN)/python -m pytest
	$(PORTABLE_ENV) $(BIN)/python -m pytest $(PORTABLE_TESTS)

demo: $(STAMP)
	$(BIN)/fusion-adapter demo --out runs/demo

demo-rgbd: $(STAMP)
	$(BIN)/fusion-adapter demo --recipe tomp_tiny-depth-camouflage --out runs/demo-rgbd

clean:
	rm -rf $(VENV) runs/demo runs/demo-rgbd .pytest_cache
