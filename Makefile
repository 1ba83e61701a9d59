# Two commands do all the set-up on a fresh machine:
#   make demo   render the synthetic world, train, evaluate, draw
#   make test   install and run the test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
TORCH_VERSION ?= 2.13.0

.PHONY: install test demo demo-bevdepth clean

$(VENV)/.installed: setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip==24.3.1
	# torch first: the CPU build from local disk (plain `torch` would pull CUDA).
	$(PIP) install --quiet torch==$(TORCH_VERSION)
	$(PIP) install --quiet -e ".[test,deploy]"
	touch $@

install: $(VENV)/.installed

test: install
	$(PY) -m pytest tests

demo: install
	$(PY) -m iabev_plugin demo

# the BEVDepth baseline alone (the same world, its own CPU config)
demo-bevdepth: install
	$(PY) -m iabev_plugin demo --work-dir work_dirs/demo_bevdepth \
		--config configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py

clean:
	rm -rf $(VENV) work_dirs
