# ipao: the study in two commands.
#   make reproduce   the whole study (P101, P111, P114; 500 scenarios)  -> results/
#   make ablations   IPAO with the oracle and adaptive-period predictors on the same 500
#                    scenarios, then the other IPAO ablations  -> results/ablations/
#   make test        the fast test suite (about 6 min with the install): before every commit
#   make test-all    every test, the slow ones included (CI runs this)
# Each creates .venv and installs ipao on first use.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
IPAO   := $(BIN)/ipao
STAMP  := $(VENV)/.installed
export OPENBLAS_NUM_THREADS := 1
export MKL_NUM_THREADS := 1
export MPLBACKEND := Agg

PHANTOMS ?= P101 P111 P114
WORKERS  ?= 2
# IPAO's predictor ablations on all 500 scenarios: make ablations runs these (set below);
# make reproduce none, unless given (make reproduce PREDICTOR_ABLATIONS=oracle,adaptive-period)
ablations: PREDICTOR_ABLATIONS ?= oracle,adaptive-period

ABLATIONS ?= all
ABLATION_PHANTOMS ?= P101 P111 P114
ABLATION_SCENARIOS ?= 200
DATA_ABLATIONS ?= all
DATA_ABLATION_PHANTOMS ?= P101

BEYOND_PHANTOMS ?= P101 P111 P114
BEYOND_SCENARIOS ?= 200
# setup and range errors (issue 36): the error set, breathing scenarios per error scenario
BEYOND_UNCERTAINTY ?= lung
BEYOND_UNCERTAINTY_SCENARIOS ?= 50
# 1: delete each phantom's perturbed dose after its runs (disk for one phantom's set at a time)
BEYOND_DROP_PERTURBED ?= 0
DROP_FLAG = $(if $(filter 1,$(BEYOND_DROP_PERTURBED)),--drop-perturbed)

.PHONY: all install test test-all reproduce reproduce-quick ablations beyond beyond-quick beyond-uncertainty bench bench-dicom dicom-roundtrip plan-roundtrip mc-env lint clean help

help:
	@echo "make reproduce        run the whole study (generate, optimize, evaluate, report)"
	@echo "make reproduce-quick  the same on the tiny phantom with few scenarios (minutes)"
	@echo "make test             the fast tests (tiny and synthetic data; about 6 min): before each commit"
	@echo "make test-all         every test, the study-scale ones too (about 9 min; what CI runs)"
	@echo "make ablations        the IPAO ablation study (data/ablations.toml; the predictor"
	@echo "                      ablations on all 500 scenarios) -> results/ablations/"
	@echo "make beyond           the study under irregular breathing and delivery-time uncertainty"
	@echo "                      (existing data files, BEYOND_SCENARIOS), then under setup and range"
	@echo "                      errors (BEYOND_UNCERTAINTY, BEYOND_UNCERTAINTY_SCENARIOS) -> results/beyond/"
	@echo "make beyond-uncertainty  the setup and range error runs alone (BEYOND_DROP_PERTURBED=1:"
	@echo "                      one phantom's perturbed dose on disk at a time)"
	@echo "make bench            solver and replay benchmarks -> results/bench.json, then the"
	@echo "                      clinical-size DICOM import -> results/bench_dicom.json"
	@echo "make dicom-roundtrip  P101 -> DICOM -> ipao import, the study on both (20 scenarios)"
	@echo "                      -> results/dicom_roundtrip.csv (about 20 min on 2 cores)"
	@echo "make plan-roundtrip   P101's plans and IPAO as RT Ion Plan + RT Dose, read back, and"
	@echo "                      an outside reader's DVH -> results/plan_roundtrip.csv (needs"
	@echo "                      data/P101.h5 with plans; about 3 min)"
	@echo "make mc-env           MCsquare (the Monte Carlo of ipao validate-dose) from the"
	@echo "                      opentps-core 2.0.0 wheel -> .mcsquare/"
	@echo "make lint             ruff"
	@echo "make clean            remove generated data, caches and the virtual environment"

$(STAMP): pyproject.toml
	@test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster,dicom]'
	@touch $(STAMP)

install: $(STAMP)

# TEST_WORKERS pytest-xdist workers (1: in this process, for a debugger); --dist loadfile
# keeps a file's tests on one worker, so a module's shared fixtures are built once
TEST_WORKERS ?= 2
PYTEST := $(BIN)/python -m pytest -q $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

test: $(STAMP)
	$(PYTEST) -m "not slow"

test-all: $(STAMP)
	$(PYTEST)

reproduce: $(STAMP)
	$(BIN)/python -m ipao.reproduce --phantoms $(PHANTOMS) --workers $(WORKERS) \
		--predictor-ablations "$(PREDICTOR_ABLATIONS)"

ablations: $(STAMP)
	$(BIN)/python -m ipao.reproduce --phantoms $(ABLATION_PHANTOMS) --workers $(WORKERS) \
		--predictor-ablations "$(PREDICTOR_ABLATIONS)" \
		--ablations $(ABLATIONS) --ablation-scenarios $(ABLATION_SCENARIOS)
	$(BIN)/python -m ipao.reproduce --ablations-only --phantoms $(DATA_ABLATION_PHANTOMS) \
		--workers $(WORKERS) --data-ablations $(DATA_ABLATIONS) --ablation-scenarios $(ABLATION_SCENARIOS)

reproduce-quick: $(STAMP)
	$(BIN)/python -m ipao.reproduce --quick --workers $(WORKERS)

beyond: $(STAMP)
	$(BIN)/python -m ipao.beyond --phantoms $(BEYOND_PHANTOMS) --scenarios $(BEYOND_SCENARIOS) \
		--workers $(WORKERS) --uncertainty "$(BEYOND_UNCERTAINTY)" \
		--uncertainty-scenarios $(BEYOND_UNCERTAINTY_SCENARIOS) $(DROP_FLAG)

beyond-uncertainty: $(STAMP)
	$(BIN)/python -m ipao.beyond --phantoms $(BEYOND_PHANTOMS) --workers $(WORKERS) --only-uncertainty \
		--uncertainty "$(BEYOND_UNCERTAINTY)" --uncertainty-scenarios $(BEYOND_UNCERTAINTY_SCENARIOS) $(DROP_FLAG)

beyond-quick: $(STAMP)
	$(BIN)/python -m ipao.beyond --phantoms tiny --scenarios 20 --workers $(WORKERS) --results results/quick \
		--uncertainty "z+3mm,range+3.5%,range-3.5%" --uncertainty-scenarios 10

# make bench: the solver and replay sections, then the clinical-size DICOM import (~10 min;
# make bench-dicom runs that alone, BENCH_DICOM=0 skips it)
BENCH_DICOM ?= 1
bench: $(STAMP)
	$(IPAO) bench
	@if [ "$(BENCH_DICOM)" = "1" ]; then $(MAKE) --no-print-directory bench-dicom; fi

bench-dicom: $(STAMP)
	$(IPAO) bench --no-solvers --dicom -o results/bench_dicom.json

# not part of make test: it builds, exports, imports and evaluates P101 twice
ROUNDTRIP_PHANTOM ?= P101
ROUNDTRIP_SCENARIOS ?= 20
dicom-roundtrip: $(STAMP)
	$(BIN)/python -m ipao.dicom.roundtrip --phantom $(ROUNDTRIP_PHANTOM) \
		--scenarios $(ROUNDTRIP_SCENARIOS) --workers 1

# P101's stored plans and IPAO (nominal) out as DICOM and back (issue 34): spots, MU, dose, and
# CTV/OAR DVH numbers from the RT Dose + RT Structure Set by a reader that uses no ipao code
PLAN_ROUNDTRIP_PHANTOM ?= P101
plan-roundtrip: $(STAMP)
	$(BIN)/python -m ipao.dicom.plan_roundtrip --phantom $(PLAN_ROUNDTRIP_PHANTOM)

# MCsquare for `ipao validate-dose`: the opentps-core 2.0.0 wheel fetched from the registry and
# only its MCsquare folder unpacked (binaries, Materials/, Scanners/, BDL/) into .mcsquare/
# (git-ignored); ipao writes MCsquare's inputs and runs the binary itself, so opentps (which
# pins numpy < 2) is never installed. docs/method.md §4.3.
MCSQUARE_DIR ?= .mcsquare
mc-env: $(STAMP)
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	$(BIN)/python -m pip download --quiet --no-deps --only-binary=:all: opentps-core==2.0.0 -d "$$tmp" && \
	$(BIN)/python -m ipao.dose.mcsquare unpack "$$tmp"/opentps_core-2.0.0-*.whl $(MCSQUARE_DIR)

lint: $(STAMP)
	$(BIN)/ruff check pipeline cli tests

clean:
	rm -rf data/*.h5 data/*.uncertainty data/.*.tmp data/dicom_roundtrip .pytest_cache .ruff_cache build *.egg-info results/tiny results/quick
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
	rm -rf $(VENV)
