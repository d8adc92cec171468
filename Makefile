# chladni-models: set-up, tests and the staged demo pipeline.
# `make demo` and `make test` are all a fresh machine needs; set-up happens on demand in .venv.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
CHLADNI := $(BIN)/chladni
STAMP := $(VENV)/.installed
DEMO := out/demo
RECORDING := raw_videos/default
SEED ?= 0
JOBS ?= 2
# Worker processes of the test suite (pytest-xdist); 0 runs it in this process.
TEST_WORKERS ?= 2

.PHONY: help setup test test-all lint demo bench clean

help:
	@echo "make demo      set up, run the whole pipeline on the embedded default recording, print the report path"
	@echo "make test      set up, run the test suite (slow end-to-end tests excluded; make test-all runs them)"
	@echo "make setup     create $(VENV) and install the project with its test extras"
	@echo "make lint      ruff over the code"
	@echo "make bench     run the benchmarks in benchmarks/"
	@echo "make clean     remove generated outputs (out/, generated recordings) and caches; keeps $(VENV)"
	@echo "Stage targets (file dependencies, re-run only what changed): $(DEMO)/reference.parquet,"
	@echo "  $(RECORDING)/plays.csv, $(DEMO)/tracks.parquet, $(DEMO)/samples.parquet, $(DEMO)/plate.parquet, ..."

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned: the machines carry a local CPU build of exactly this release.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $@

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check chladni_models pipelines tests benchmarks
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS)

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m ""

lint: $(STAMP)
	$(BIN)/ruff check chladni_models pipelines tests benchmarks

bench: $(STAMP)
	@for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b || exit $$?; done

# ---------------------------------------------------------------- demo pipeline, one target per stage
$(DEMO)/reference.parquet: $(STAMP)
	$(CHLADNI) synth-plate --seed $(SEED) --out $@

$(DEMO)/reference_fields.png: $(DEMO)/reference.parquet
	$(CHLADNI) info $< --plot $@ > $(DEMO)/reference_info.txt
	@head -n 5 $(DEMO)/reference_info.txt

$(RECORDING)/plays.csv: $(DEMO)/reference.parquet
	$(CHLADNI) synth-recording --truth $< --out $(RECORDING) --seed $(SEED) --force

$(DEMO)/tracks.parquet: $(RECORDING)/plays.csv
	$(CHLADNI) track $(RECORDING) --out $@ --jobs $(JOBS)

$(DEMO)/samples.parquet: $(DEMO)/tracks.parquet
	$(CHLADNI) samples $< --recording $(RECORDING) --out $@

$(DEMO)/plate.parquet: $(DEMO)/samples.parquet
	$(CHLADNI) fit $< --out $@ --grid 51 --jobs $(JOBS)

$(DEMO)/fit_vs_truth.txt: $(DEMO)/plate.parquet $(DEMO)/reference.parquet
	$(CHLADNI) compare $^ --inner-fraction 0.8 > $@.tmp && mv $@.tmp $@
	@head -n 2 $@

# The lab's one-particle task (upper left to upper right), learned on the plate model fitted from the video,
# for the paper's N_e = 200 episodes (the report shows the policy after 10, 50, 100, 150 and 200).
TASK := --start "10,10" --target "40,10" --tolerance-mm 1.5

$(DEMO)/run/policy.json: $(DEMO)/plate.parquet
	$(CHLADNI) train --model $< $(TASK) --episodes 200 --seed $(SEED) --force --out $(DEMO)/run

$(DEMO)/evaluation.json: $(DEMO)/run/policy.json $(DEMO)/plate.parquet
	$(CHLADNI) evaluate $(DEMO)/run --model $(DEMO)/plate.parquet --seed $(SEED) --out $@

$(DEMO)/report/index.html: $(DEMO)/evaluation.json $(DEMO)/reference.parquet
	$(CHLADNI) report $(DEMO)/run --model $(DEMO)/plate.parquet --truth $(DEMO)/reference.parquet --evaluation $(DEMO)/evaluation.json --force --out $(DEMO)/report

# Stages in demo order as COMMAND:TARGET; the demo stops (and says so) at the first stage not yet built.
DEMO_STAGES := synth-plate:$(DEMO)/reference_fields.png synth-recording:$(RECORDING)/plays.csv \
	track:$(DEMO)/tracks.parquet samples:$(DEMO)/samples.parquet fit:$(DEMO)/fit_vs_truth.txt \
	train:$(DEMO)/run/policy.json evaluate:$(DEMO)/evaluation.json report:$(DEMO)/report/index.html

demo: $(STAMP)
	@for stage in $(DEMO_STAGES); do \
	  cmd=$${stage%%:*}; target=$${stage#*:}; \
	  if ! $(CHLADNI) $$cmd --help >/dev/null 2>&1; then \
	    echo "demo: stage '$$cmd' is not part of this version yet; stopped after the stages that exist."; \
	    break; \
	  fi; \
	  $(MAKE) --no-print-directory $$target || exit $$?; \
	done; \
	if [ -f $(DEMO)/report/index.html ]; then \
	  echo "demo: done; the report is $(abspath $(DEMO))/report/index.html (every output in $(abspath $(DEMO))/)"; \
	else echo "demo: done; the fields plot is $(abspath $(DEMO))/reference_fields.png"; fi

clean:
	rm -rf out .pytest_cache .ruff_cache
	find $(RECORDING) -mindepth 1 -delete 2>/dev/null || true
	find . -name __pycache__ -not -path './$(VENV)/*' -prune -exec rm -rf {} +
