# The two commands of the README, plus benchmarks. Each target sets the machine up first (idempotent).
SHELL := /bin/bash
VENV ?= .venv
GSM := $(VENV)/bin/gsm
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
export OMP_WAIT_POLICY ?= PASSIVE
export HF_HUB_OFFLINE := 1

.PHONY: setup demo demo-quick test bench bench-bus schemas

setup:
	@bash scripts/bootstrap.sh

demo: setup
	$(GSM) demo --out out/demo

demo-quick: setup
	$(GSM) demo --quick --out out/demo-quick

test: setup
	$(VENV)/bin/python -m pytest

schemas: setup
	$(GSM) schemas

bench-bus: setup
	$(GSM) bench bus --frames 300 --rate 30

bench: bench-bus
