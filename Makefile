# Two commands do all the set-up on a fresh machine:
#   make demo   render the synthetic worlds, train (warm start, then BEVDepth and
#               IA-BEV from it), evaluate side by side, draw
#   make test   install and run the test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
TORCH_VERSION ?= 2.13.0

# mmdetection3d interop (tests/interop): pure wheels only, --no-deps so that pip
# cannot touch our pins (letting it resolve pulls numpy 2 and opencv-python).
# mmcv-lite has no compiled ops: the opt-in iabev_plugin.compat.mmcv_lite
# stands in for mmcv._ext (the tests use it as a user does).  numba / llvmlite: mmdet3d's box ops and circle
# NMS; trimesh, six, terminaltables: imported by mmdet3d / mmdet at import.
# mmengine's `mmdet3d::` config bases need pkg_resources: setuptools is added
# only to a venv that has none.
MMDET3D_WHEELS := mmcv-lite==2.1.0 mmdet==3.3.0 mmdet3d==1.4.0 \
	numba==0.60.0 llvmlite==0.43.0 trimesh==4.4.9 six==1.17.0 \
	terminaltables==3.1.10
SETUPTOOLS_VERSION ?= 75.8.0

.PHONY: install install-mmdet3d mmdet3d-checkout test test-mmdet3d test-bevfusion demo \
	demo-bevdepth clean

$(VENV)/.installed: setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip==24.3.1
	# torch first: the CPU build from local disk (plain `torch` would pull CUDA).
	$(PIP) install --quiet torch==$(TORCH_VERSION)
	$(PIP) install --quiet -e ".[test,deploy]"
	touch $@

install: $(VENV)/.installed

# fails if the install changed or removed any package that was there before
$(VENV)/.mmdet3d: $(VENV)/.installed Makefile
	$(PIP) freeze --all --exclude-editable | sort > $@.before
	$(PIP) install --quiet --no-deps $(MMDET3D_WHEELS)
	$(PY) -c "import pkg_resources" 2>/dev/null || \
		$(PIP) install --quiet --no-deps setuptools==$(SETUPTOOLS_VERSION)
	$(PIP) freeze --all --exclude-editable | sort > $@.after
	@# setuptools may be replaced by one that still has pkg_resources (mmdet3d's
	@# config bases need it); it is a build tool, not one of our pins
	@changed="$$(comm -23 $@.before $@.after | grep -v '^setuptools==')"; if [ -n "$$changed" ]; then \
		echo "install-mmdet3d changed pinned packages: $$changed"; exit 1; fi
	rm -f $@.before $@.after
	touch $@

install-mmdet3d: $(VENV)/.mmdet3d

# BEVFusion's project files (projects/BEVFusion) are in no mmdet3d wheel or
# sdist: the examples/mmdet3d/bevfusion*.py configs and their tests need an
# mmdetection3d v1.4.0 checkout.  Clones one from GitHub into MMDET3D_ROOT
# (default third_party/mmdetection3d, ignored by git); needs network access to
# GitHub (CI machines have none: there tests/interop/test_bevfusion_checkout.py
# skips).  Nothing of it is copied into this repository.
MMDET3D_ROOT ?= third_party/mmdetection3d
MMDET3D_TAG  ?= v1.4.0
mmdet3d-checkout: $(MMDET3D_ROOT)/projects/BEVFusion

$(MMDET3D_ROOT)/projects/BEVFusion:
	git clone --depth 1 --branch $(MMDET3D_TAG) \
		https://github.com/open-mmlab/mmdetection3d.git $(MMDET3D_ROOT)

# the BEVFusion examples against the checkout (minutes: Swin-T on six cameras)
test-bevfusion: install-mmdet3d mmdet3d-checkout
	MMDET3D_ROOT=$(abspath $(MMDET3D_ROOT)) $(PY) -m pytest \
		tests/interop/test_bevfusion_checkout.py

# `make test` = the whole suite on the CPU's own kernels and torch's thread
# count, then the numerics-sensitive tests (tests/conftest.py marks every test
# of tests/ops, models, deploy, evaluation `numerics` but the few marked
# `main_pass_only`) again on another CPU path: AVX2 kernels (ATen's dispatch
# and oneDNN's, as on an AVX2-only CPU, where an AVX-512 CI machine would
# never go) at 1 and at 2 intra-op threads (IABEV_CPU_THREADS pins torch's
# count for the whole run; tests/conftest.py).
NUMERICS_TESTS := tests/ops tests/models tests/deploy tests/evaluation
AVX2_ENV := ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2

test: install install-mmdet3d
	$(PY) -m pytest tests
	$(AVX2_ENV) OMP_NUM_THREADS=1 IABEV_CPU_THREADS=1 \
		$(PY) -m pytest -m numerics $(NUMERICS_TESTS)
	$(AVX2_ENV) IABEV_CPU_THREADS=2 \
		$(PY) -m pytest -m numerics $(NUMERICS_TESTS)

test-mmdet3d: install-mmdet3d
	$(PY) -m pytest tests/interop tests/compat tests/registry \
		tests/configs/test_mmdet3d_scope.py

demo: install
	$(PY) -m iabev_plugin demo

# the BEVDepth baseline alone, from scratch (the same world, its own CPU config
# and schedule)
demo-bevdepth: install
	$(PY) -m iabev_plugin demo --from-scratch --work-dir work_dirs/demo_bevdepth \
		--config configs/bevdepth/bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py

clean:
	rm -rf $(VENV) work_dirs
