# The two commands of the README, plus benchmarks. Each target sets the machine up first (idempotent).
SHELL := /bin/bash
VENV ?= .venv
GSM := $(VENV)/bin/gsm
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
export OMP_WAIT_POLICY ?= PASSIVE
export HF_HUB_OFFLINE := 1

.PHONY: setup demo demo-quick test test-deploy pretrain bench bench-bus bench-sim bench-map bench-lift bench-plan bench-localize bench-localize-open bench-load bench-eval schemas

setup:
	@bash scripts/bootstrap.sh

demo: setup
	$(GSM) demo --out out/demo

demo-quick: setup
	$(GSM) demo --quick --out out/demo-quick

test: setup
	$(VENV)/bin/python -m pytest

# The image built and compose.yaml run end to end on this host's docker (docs/deployment.md); run it
# before a change to docker/ or compose.yaml lands.
test-deploy: setup
	$(VENV)/bin/python scripts/test_deploy.py

# Pre-trains the scorer by the measured recipe into the builtin weights' path
# (services/localization/weights/scorer_pretrained.pt; none ship, see docs/benchmarks.md), where fine-tuning starts.
pretrain: setup
	$(GSM) localize pretrain --work out/pretrain

schemas: setup
	$(GSM) schemas

bench-bus: setup
	$(GSM) bench bus --frames 300 --rate 30

bench-sim: setup
	$(GSM) sim bench

bench-map: setup
	$(GSM) map bench --quick

bench-lift: setup
	$(GSM) lift bench

bench-plan: setup
	$(GSM) plan bench

bench-localize: setup
	$(GSM) localize bench

bench-localize-open: setup
	$(GSM) localize bench --seed 0 --episodes 12 --no-category --methods gauscoremap,no_global,gaussnav
	$(GSM) localize bench --seed 3 --episodes 12 --no-category --methods gauscoremap,no_global,gaussnav

bench-load: setup
	$(GSM) gateway bench --work out/bench-load

# The full-scale Instance ImageNav evaluation (10 homes x 10 episodes x every method; resumable).
bench-eval: setup
	$(GSM) eval iin --preset fast --homes 10 --episodes 10 --out out/eval-iin

# Every benchmark, in pipeline order (each prints its numbers; none asserts).
bench: bench-bus bench-sim bench-map bench-lift bench-plan bench-localize bench-load
