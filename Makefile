# Public verbs of the project. Every target bootstraps .venv on a fresh machine.
#   make test        run the fast test suite (CI)
#   make test-slow   the slow tier: end-to-end runs (the demo's acceptance, long trainings)
#   make demo        the main job on the embedded synthetic dataset (no downloads)
#   make precompute  SPEC=...  normalize -> template -> DDK trajectories
#   make train       SPEC=...  fit the regressor on the spec's trajectory store
#   make eval        EVAL_SPEC=... (or SPEC=...)  DDK vs the GDK baseline: train both, sample, metrics -> report/
#   make eval-real   the same on the shared pottery vessels (../shared/data), about an hour -> report_pottery/
#   make bench       speed/memory benchmarks, printed as ratios to a baseline measured in the same run
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The CPU wheel of this version is on disk here; a GPU user installs their own torch into
# .venv first and this step leaves it alone.
TORCH_VERSION ?= 2.13.0
SPEC ?= data_specs/specs/demo.toml
# `make eval SPEC=x.toml` works too; REPORT_ARGS passes options to `ddm-train report` (see its --help).
EVAL_SPEC ?= $(if $(filter command line,$(origin SPEC)),$(SPEC),data_specs/specs/eval_cpu.toml)
REPORT ?= report
REPORT_ARGS ?=
REAL_SPEC ?= data_specs/specs/pottery_cpu.toml
REAL_REPORT ?= report_pottery
DEMO_OUT := runs/demo
STAMP := $(VENV)/.installed

.PHONY: venv test test-slow test-all demo precompute normalize template ddk train sample evaluate eval eval-real inspect bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q torch==$(TORCH_VERSION)
	$(BIN)/pip install -q -e '.[test]'
	touch $@

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow -s

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

# The main job on the embedded dataset: precompute, train, sample, evaluate, pictures.
# The DDK runs as two shards, one per core, into the same store (each shape is written once);
# training runs as two DDP processes (torchrun, gloo), 8 pairs each per step.
demo: $(STAMP)
	$(BIN)/ddm-pipeline precompute data_specs/specs/demo.toml --jobs 2
	$(BIN)/torchrun --standalone --nproc_per_node 2 -m trainer fit data_specs/specs/demo.toml --resume
	@# sampling and the figures are redone only when the checkpoint is newer than them
	@[ $(DEMO_OUT)/samples/samples.npy -nt $(DEMO_OUT)/train/checkpoint.pt ] && echo "sample: $(DEMO_OUT)/samples is up to date" || \
		$(BIN)/ddm-train sample $(DEMO_OUT)/train/checkpoint.pt --n 16 --output $(DEMO_OUT)/samples
	@[ $(DEMO_OUT)/metrics.json -nt $(DEMO_OUT)/samples/samples.npy ] && echo "evaluate: $(DEMO_OUT)/metrics.json is up to date" || \
		$(BIN)/ddm-train evaluate $(DEMO_OUT)/samples/samples.npy $(DEMO_OUT)/trajectories.zarr --split test --output $(DEMO_OUT)/metrics.json
	@[ $(DEMO_OUT)/heldout.json -nt $(DEMO_OUT)/train/checkpoint.pt ] && echo "score: $(DEMO_OUT)/heldout.json is up to date" || \
		$(BIN)/ddm-train score $(DEMO_OUT)/train/checkpoint.pt $(DEMO_OUT)/trajectories.zarr --samples 48 --output $(DEMO_OUT)/heldout.json
	@echo "demo outputs in $(DEMO_OUT)/: trajectories.zarr, template.png, ddk_strip.png, train/loss.png, train/checkpoint.pt, samples/samples.png, samples/samples.npy, samples/shapes/, metrics.json, heldout.json"

precompute: $(STAMP)
	$(BIN)/ddm-pipeline precompute $(SPEC)

normalize: $(STAMP)
	$(BIN)/ddm-pipeline normalize $(SPEC)

template: $(STAMP)
	$(BIN)/ddm-pipeline template $(SPEC)

ddk: $(STAMP)
	$(BIN)/ddm-pipeline ddk $(SPEC)

inspect: $(STAMP)
	$(BIN)/ddm-pipeline inspect $(STORE)

train: $(STAMP)
	$(BIN)/ddm-train fit $(SPEC) --resume

sample: $(STAMP)
	$(BIN)/ddm-train sample $(CHECKPOINT)

# Precompute is resumable and skips an up-to-date store, so this only builds what is missing.
eval: $(STAMP)
	$(BIN)/ddm-pipeline precompute $(EVAL_SPEC)
	$(BIN)/ddm-train report $(EVAL_SPEC) --output $(REPORT) --jobs 2 $(REPORT_ARGS)

# Real data: two DDK processes, then both models trained at once (one process each).
# Only the CD metrics (the issue's bar) by default: REPORT_ARGS="--emd approx" adds EMD (hours).
eval-real: $(STAMP)
	$(BIN)/ddm-pipeline precompute $(REAL_SPEC) --jobs 2
	$(BIN)/ddm-train report $(REAL_SPEC) --output $(REAL_REPORT) --jobs 2 --emd none $(REPORT_ARGS)

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf runs report report_pottery
