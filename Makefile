# syncpose: every target below only calls the `syncpose` CLI (or pytest) inside the project venv.
# `make annotate` and `make test` each do the whole set-up on a fresh machine via `make install`.

PYTHON      ?= python3
VENV        ?= .venv
BIN         := $(VENV)/bin
TORCH_PIN   ?= torch==2.13.0
DATASET     ?= demo
RUN_DIR     ?= runs/$(DATASET)
ROOT        ?=
STAGE       ?= ingest
FORMAT      ?= tum
ARGS        ?=
METHODS     ?= syncpose,colmap,glomap,orbslam3,open3d
STAMP       := $(VENV)/.installed

ROOT_ARG    := $(if $(ROOT),--root $(ROOT),)

.PHONY: install annotate stage export report status evaluate test test-slow benchmark benchmark-speed benchmark-accuracy benchmark-methods benchmark-mesh clean-venv help

help:
	@echo "make annotate [DATASET=demo|eth3d|tum|folder ROOT=PATH]   run the whole plan"
	@echo "make stage STAGE=<stage> DATASET=<name>                    run one stage"
	@echo "make export DATASET=<name> FORMAT=tum|colmap|nerfstudio|scannet|mesh|rerun"
	@echo "make report DATASET=<name>    (runs/<name>/report.html: one offline page of the run)"
	@echo "make status DATASET=<name>    make test    make benchmark    make benchmark-speed    make benchmark-accuracy"
	@echo "make benchmark-methods DATASET=<name> [METHODS=syncpose,colmap,glomap,orbslam3,open3d]"

install: $(STAMP)

# System packages (open3d needs libusb; the report tests use a headless chromium), then torch first so no CUDA build is pulled, then the project.
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  if [ "$$(id -u)" = "0" ]; then apt-get update -qq && apt-get install -y -qq libusb-1.0-0; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq libusb-1.0-0; fi; \
	fi
	@if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then \
	  echo "installing chromium (headless browser for the report tests)"; \
	  if [ "$$(id -u)" = "0" ]; then apt-get update -qq && apt-get install -y -qq chromium; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq chromium; fi; \
	fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_PIN)"
	$(BIN)/python -m pip install -q -e '.[test,bench,ray,rerun]'
	touch $(STAMP)

annotate: install
	$(BIN)/syncpose annotate --dataset $(DATASET) $(ROOT_ARG) --run-dir $(RUN_DIR) $(ARGS)

stage: install
	$(BIN)/syncpose $(STAGE) --dataset $(DATASET) $(if $(filter ingest,$(STAGE)),$(ROOT_ARG),) --run-dir $(RUN_DIR) $(ARGS)

export: install
	$(BIN)/syncpose export --run-dir $(RUN_DIR) --format $(FORMAT) $(ARGS)

report: install
	$(BIN)/syncpose report --run-dir $(RUN_DIR) $(ARGS)

evaluate: install
	$(BIN)/syncpose evaluate --run-dir $(RUN_DIR) $(ARGS)

status: install
	$(BIN)/syncpose status --run-dir $(RUN_DIR)

test: install
	$(BIN)/python -m pytest -q $(ARGS)

test-slow: install
	$(BIN)/python -m pytest -q -m slow $(ARGS)

benchmark: install
	$(BIN)/python benchmarks/run_all.py $(ARGS)

benchmark-speed: install
	$(BIN)/python benchmarks/estimate_benchmark.py $(ARGS)

benchmark-accuracy: install
	$(BIN)/python benchmarks/accuracy_benchmark.py $(ARGS)

benchmark-mesh: install
	$(BIN)/python benchmarks/mesh_benchmark.py $(ARGS)

# Every method on every sequence of the run (resumable); a sequence that fails to ingest does not stop it.
benchmark-methods: install
	-$(BIN)/syncpose ingest --dataset $(DATASET) $(ROOT_ARG) --run-dir $(RUN_DIR)
	$(BIN)/python benchmarks/methods_benchmark.py --run-dir $(RUN_DIR) --methods $(METHODS) $(ARGS)

clean-venv:
	rm -rf $(VENV)
