# The two README commands: `make demo` (the whole chain on the embedded synthetic default, CPU)
# and `make test` (the test suite). Each creates .venv if missing and installs what it needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
JOBS   ?= 2
# PyPI's Linux torch wheel is the CUDA build (it pulls the multi-GB nvidia-* packages); the CPU
# build is torch==2.13.0+cpu on PyTorch's CPU index. macOS wheels on PyPI are CPU-only already.
ifeq ($(shell uname -s),Darwin)
TORCH_CPU ?= "torch==2.13.0"
else
TORCH_CPU ?= "torch==2.13.0+cpu" --extra-index-url https://download.pytorch.org/whl/cpu
endif

.PHONY: demo test test-all lint clean-results install

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@# No CUDA here: take the CPU wheel first so no multi-GB CUDA build is pulled in.
	@if ! command -v nvidia-smi >/dev/null 2>&1 && ! $(PY) -c "import torch" >/dev/null 2>&1; then \
		$(PY) -m pip install -q --no-deps $(TORCH_CPU); fi
	@# (--no-deps: only torch comes from the CPU index; the next step installs its dependencies)
	$(PY) -m pip install -q -e ".[dev]"
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/snakemake results/synthetic_tiny.json tables/synthetic.md --profile workflow/profiles/local --cores $(JOBS)

test: $(STAMP)
	@$(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest: no tests were collected (exit 5)"; fi; exit $$rc

test-all: $(STAMP)
	$(PY) -m pytest -q -m ""

lint: $(STAMP)
	$(VENV)/bin/snakemake --lint
	$(VENV)/bin/snakemake -n results/real275_swinl.json --quiet all

clean-results:
	rm -rf results tables logs
