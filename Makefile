# Both targets set everything up on a fresh machine: .venv from pinned requirements, then the package.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install bench clean

$(STAMP): requirements.txt setup.py package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/deformus demo --out out/demo

test: $(STAMP)
	ROS_AUTOMATIC_DISCOVERY_RANGE=OFF OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q tests

bench: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/deformus bench --out bench/results

clean:
	rm -rf $(VENV) out build install log
