# satpose: two commands on a fresh machine with Python 3.11 —
#   make demo   the paper's scenario, rendered, at a size that finishes in minutes
#   make test   the test suite
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test llvm venv clean bench

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "satpose needs $(PYTHON) on PATH (set PYTHON=... to override)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,dist]'
	@touch $@

venv: $(STAMP)

# drjit's LLVM backend needs libLLVM > 15 (14/15 crash the JIT with "Cannot select: fminimum").
# Debian's libllvm19 works and is found automatically once installed.
llvm: $(STAMP)
	@if ! $(PY) -m pipeline.llvm_check --quiet; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian's libllvm19 for drjit's LLVM backend"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null; \
	    $(PY) -m pipeline.llvm_check || exit 1; \
	  else \
	    $(PY) -m pipeline.llvm_check; \
	    echo "satpose: install libLLVM 16 or newer (Debian: 'sudo apt-get install libllvm19'), then rerun make"; exit 1; \
	  fi; \
	fi

test: llvm
	$(PY) -m pytest -q

# The paper's scenario, first 10 s, rendered at 512² (same field of view as the 2048² camera)
# beside the synthetic mode over the same 10 s, with the evaluation windows shrunk to fit.
# Rerunning resumes the rendered sequence.
DEMO_OUT ?= outputs/demo
DEMO_ARGS ?= --duration 10 --set 'render.resolution_px=[512,512]' \
  --set evaluation.convergence_s=5.0 --set 'evaluation.rotation_window_s=[5.0,10.0]' \
  --set 'evaluation.inertia_window_s=[8.0,10.0]'
demo: llvm
	$(VENV)/bin/satpose run --mode synthetic $(DEMO_ARGS) --out $(DEMO_OUT)/synthetic --quiet
	$(VENV)/bin/satpose run --mode rendered $(DEMO_ARGS) --out $(DEMO_OUT)/rendered --no-report
	@$(VENV)/bin/satpose report $(DEMO_OUT)/rendered --compare-to $(DEMO_OUT)/synthetic \
	  | sed 's/^/report: /'

bench: llvm
	$(VENV)/bin/satpose bench

clean:
	rm -rf $(VENV) build *.egg-info
