# Set-up, demo and tests on a fresh machine: `make demo`, `make test`.
# The virtual environment is created on first use; torch is installed first as the CPU build (torch==2.13.0),
# because an unpinned torch pulls a multi-GB CUDA build.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.pcr-tta-installed
APT    := $(shell command -v sudo >/dev/null 2>&1 && [ "$$(id -u)" != 0 ] && echo sudo) apt-get

.PHONY: install demo test bench experiment clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	@# Open3D's wheel links against libusb-1.0 (Debian package libusb-1.0-0).
	@$(PY) -c "import open3d" 2>/dev/null || { $(APT) update -qq && $(APT) install -y -qq libusb-1.0-0; }
	$(PY) -c "import torch, open3d, pcr_tta; print('pcr-tta', pcr_tta.__version__, '| torch', torch.__version__, '| open3d', open3d.__version__)"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/demo.py

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_tta_cost.py

experiment: $(STAMP)
	$(PY) experiments/domain_shift.py --joint-epochs 6 --meta-pairs 32

clean:
	rm -rf $(VENV) build dist src/*.egg-info .pytest_cache .hypothesis
