# The two commands of the README: `make demo` (main job on built-in data) and `make test`.
# `make demo` needs no root: only `make test` installs system packages (scripts/setup.sh --test).
# T2S_TORCH=cuda make demo   installs the CUDA build of torch instead of the CPU one (scripts/setup.sh).
VENV ?= .venv
DEMO_DIR ?= demo
BIN := $(VENV)/bin

.PHONY: setup setup-test demo test bench clean

$(VENV)/.t2s-installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV)
	touch $@

$(VENV)/.t2s-test-installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh --test $(VENV)
	touch $@ $(VENV)/.t2s-installed

setup: $(VENV)/.t2s-installed

setup-test: $(VENV)/.t2s-test-installed

demo: setup
	$(BIN)/t2s-data pipeline run pipelines/demo.toml --set workdir=$(abspath $(DEMO_DIR))
	@echo "report: $(abspath $(DEMO_DIR))/report/index.md"

# T2S_REQUIRE_BROWSER=1: the HTML-view tests fail (instead of skipping) when chromium is missing
test: setup-test
	T2S_REQUIRE_BROWSER=1 $(BIN)/python -m pytest -q tests

bench: setup-test
	$(BIN)/python -m pip install -q -e ".[dev,bench]" || echo "mesh_to_sdf not installable: the benchmark skips it"
	$(BIN)/python benchmarks/bench_sdf.py --json $(DEMO_DIR)/bench_sdf.json
	$(BIN)/python benchmarks/bench_metrics.py --json $(DEMO_DIR)/bench_metrics.json
	$(BIN)/python benchmarks/bench_touch.py --json $(DEMO_DIR)/bench_touch.json

clean:
	rm -rf $(DEMO_DIR)
