# Two commands do everything on a fresh Debian machine: `make demo` and `make test`.
# Both run `make setup` first (idempotent: apt packages, .venv, the package built and installed).
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
APT_PACKAGES := g++ cmake make libopenvdb-dev libtbb-dev libboost-iostreams-dev libembree-dev \
                libegl1 libgl1-mesa-dri libglx-mesa0 libosmesa6 chromium
JOBS ?= 2

.PHONY: setup apt venv install demo test bench lint clean dev dev-build docs

setup: apt venv install

apt:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing apt packages: $$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

venv: $(VENV)/.deps-stamp

# setuptools + wheel: with --no-build-isolation, sdist-only dependencies (connection_pool,
# from Snakemake) build with the venv's own setuptools, which a fresh venv lacks.
$(VENV)/.deps-stamp: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q scikit-build-core nanobind setuptools wheel
	$(PIP) install -q --no-build-isolation '.[test]'
	touch $@

# Rebuilds only what changed (persistent build/ dir), reinstalls the Python files.
install: venv
	$(PIP) install -q --no-build-isolation --no-deps .

# Exit 1 from `sdfbake bake` means every mesh baked but some failed validation (they are
# flagged in results/summary.csv and results/report.html): the demo shows that, it is not an error.
demo: setup
	$(VENV)/bin/sdfbake bake --config configs/default.yaml -o results -j $(JOBS); rc=$$?; \
	  if [ $$rc -gt 1 ]; then exit $$rc; fi

test: setup
	$(VENV)/bin/pytest -q

# valgrind: bench_instructions.py counts the tracer's instructions with callgrind.
bench: setup
	@$(MAKE) --no-print-directory apt APT_PACKAGES=valgrind
	$(PY) bench/run_all.py

# The generated pages: the config reference from the schema, BENCHMARKS.md from bench/results/.
docs:
	$(PY) -c 'from sdfbake.pipeline.config import reference_markdown; open("configs/README.md", "w").write(reference_markdown())'
	$(PY) bench/run_all.py --summarise-only

lint:
	$(VENV)/bin/ruff check package pipeline renderer tests bench

clean:
	rm -rf build results .snakemake

# Developer overlay: the source tree itself is imported (no reinstall after a Python edit);
# the extension is built in build/dev (serialised by a lock) and copied into renderer/.
# `make install` goes back to a normal install.
DEV_PKG := build/devpkg
dev: venv
	@$(PIP) uninstall -q -y sdfbake 2>/dev/null || true
	@mkdir -p $(DEV_PKG)/sdfbake
	@ln -sfn $(CURDIR)/package/sdfbake/__init__.py $(DEV_PKG)/sdfbake/__init__.py
	@ln -sfn $(CURDIR)/package/sdfbake/data.py $(DEV_PKG)/sdfbake/data.py
	@ln -sfn $(CURDIR)/pipeline $(DEV_PKG)/sdfbake/pipeline
	@ln -sfn $(CURDIR)/renderer $(DEV_PKG)/sdfbake/renderer
	@echo $(CURDIR)/$(DEV_PKG) > $$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/sdfbake_dev.pth
	@printf '#!%s\nfrom sdfbake.pipeline.cli import main\nraise SystemExit(main())\n' $(CURDIR)/$(PY) > $(VENV)/bin/sdfbake && chmod +x $(VENV)/bin/sdfbake
	@$(MAKE) --no-print-directory dev-build

dev-build:
	@mkdir -p build
	flock build/.dev.lock sh -c 'cmake -S . -B build/dev -G Ninja -DCMAKE_BUILD_TYPE=Release -DPython_EXECUTABLE=$(CURDIR)/$(PY) >/dev/null && cmake --build build/dev && for f in build/dev/_core*.so; do cp $$f renderer/.$${f##*/}.tmp && mv -f renderer/.$${f##*/}.tmp renderer/$${f##*/}; done'
