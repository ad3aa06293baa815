# priors3d: every target sets up what is missing first (virtual environment, packages, system
# library for open3d, Jupyter kernel), so a fresh clone needs nothing but `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
KERNEL := priors3d
STAMP := $(VENV)/.priors3d-installed
RESULTS ?= results
SEEDS ?= 1
LOOKALIKE_SEEDS ?= 2
PARTITION_SEEDS ?= 2
DENSE_SEEDS ?= 2
FINETUNE_SEEDS ?= 3

.PHONY: setup check test unit notebooks nbval reproduce reproduce-lookalike reproduce-partitions reproduce-dense reproduce-finetune lab student bench bench-deps clean-results system-libs kernel

setup: system-libs $(STAMP) kernel

# open3d's Python wheel links against libusb-1.0 (absent on minimal Debian/Ubuntu images).
system-libs:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	  else \
	    echo "open3d needs the system library libusb-1.0. Run: sudo apt-get install -y libusb-1.0-0"; \
	    exit 1; \
	  fi; \
	fi

$(STAMP): requirements.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	@# open3d brings dash, whose old-style JupyterLab extension makes JupyterLab ask for a
	@# rebuild at every start; the extension is unused here, so its source archive is removed.
	rm -f $(VENV)/share/jupyter/lab/extensions/dash-jupyterlab*.tgz
	@# No "get notified about Jupyter news?" prompt at a learner's first start (and no web request).
	mkdir -p $(VENV)/share/jupyter/lab/settings
	printf '%s\n' '{"@jupyterlab/apputils-extension:notification": {"fetchNews": "false", "checkForUpdates": false}}' \
	  > $(VENV)/share/jupyter/lab/settings/overrides.json
	@touch $(STAMP)

kernel: $(STAMP)
	@test -f $(VENV)/share/jupyter/kernels/$(KERNEL)/kernel.json || \
	  $(PY) -m ipykernel install --sys-prefix --name $(KERNEL) --display-name "Python (priors3d)"

# The environment check with the project's own interpreter (the system Python lacks the packages).
check: setup
	$(PY) environment_check.py

# Unit tests first, then every notebook through papermill in QUICK mode.
test: setup
	$(PY) -m pytest tests/unit tests/notebooks

unit: setup
	$(PY) -m pytest tests/unit

notebooks: setup
	$(PY) -m pytest tests/notebooks

# nbval runs the notebooks as they are; QUICK mode comes from the environment variable.
nbval: setup
	PRIORS3D_QUICK=1 $(PY) -m pytest --nbval-lax --nbval-cell-timeout=300 -p no:cacheprovider notebooks/

# The main job: the whole pipeline, resumable (a second run skips finished, valid steps).
reproduce: setup bench-deps
	$(PY) -m priors3d reproduce --out $(RESULTS) --seeds $(SEEDS)

# Colour against geometry where geometry cannot name the class (docs/3d-sis.md §7), outside the main job.
reproduce-lookalike: setup
	$(PY) -m priors3d reproduce --experiment lookalike --out $(RESULTS)/lookalike --seeds $(LOOKALIKE_SEEDS)

# Fig. 5.3 in miniature (docs/csc.md §9): 1, 2, 4 and 8 partitions x 256, 1024 and 2048 matches per scene.
reproduce-partitions: setup
	$(PY) -m priors3d reproduce --experiment partitions --out $(RESULTS)/partitions --seeds $(PARTITION_SEEDS)

# CSC, the released partitions and PointContrast on frame clouds at 2 cm (docs/csc.md §10): four times the matches.
reproduce-dense: setup
	$(PY) -m priors3d reproduce --experiment dense-clouds --out $(RESULTS)/dense-clouds --seeds $(DENSE_SEEDS)

# Fine-tuning with 20 and 200 labelled points per scan (docs/csc.md §11): random init, PointContrast and CSC.
reproduce-finetune: setup
	$(PY) -m priors3d reproduce --experiment finetune --out $(RESULTS)/finetune --seeds $(FINETUNE_SEEDS)

# spconv, for the sparse-convolution benchmark only (pyproject's "bench" extra); without it the benchmark
# times priors3d alone.
bench-deps: setup
	@$(PY) -c "import spconv" 2>/dev/null || $(PY) -m pip install -q -e ".[bench]" || \
	  echo "spconv did not install: bench sparse will time priors3d alone"

bench: setup bench-deps
	$(PY) -m priors3d bench fusion
	$(PY) -m priors3d bench sparse

student: setup
	$(PY) -m priors3d student --out student

# Serves the repository root (the lessons in notebooks/, your copies in student/) and opens the tour;
# 3D views load through Jupyter's own port (jupyter-server-proxy), so a remote lab needs one forwarded port.
lab: setup
	PYVISTA_TRAME_SERVER_PROXY_PREFIX=/proxy/ $(VENV)/bin/jupyter lab --ServerApp.root_dir=. --LabApp.default_url=/lab/tree/notebooks/00_tour.ipynb \
	  --MappingKernelManager.default_kernel_name=$(KERNEL) $(if $(filter 0,$(shell id -u)),--allow-root)

clean-results:
	rm -rf $(RESULTS)
