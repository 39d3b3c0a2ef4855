# The two commands of the README: `make demo` (main job on built-in data) and `make test`.
VENV ?= .venv
DEMO_DIR ?= demo
BIN := $(VENV)/bin

.PHONY: setup demo test bench clean

$(VENV)/.t2s-installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV)
	touch $@

setup: $(VENV)/.t2s-installed

demo: setup
	$(BIN)/t2s-data pipeline run pipelines/demo.toml --set workdir=$(abspath $(DEMO_DIR))
	@echo "report: $(abspath $(DEMO_DIR))/report/index.md"

test: setup
	$(BIN)/python -m pytest -q tests

bench: setup
	$(BIN)/python -m pip install -q -e ".[dev,bench]" || echo "mesh_to_sdf not installable: the benchmark skips it"
	$(BIN)/python benchmarks/bench_sdf.py --json $(DEMO_DIR)/bench_sdf.json
	$(BIN)/python benchmarks/bench_metrics.py --json $(DEMO_DIR)/bench_metrics.json
	$(BIN)/python benchmarks/bench_touch.py --json $(DEMO_DIR)/bench_touch.json

clean:
	rm -rf $(DEMO_DIR)
