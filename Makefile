# The two commands of the README: `make demo` and `make test`. Each sets itself up on a fresh clone.
PY := .venv/bin/python
STAMP := .venv/.nbp-installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

demo: $(STAMP)
	$(PY) -m nbp.cli demo --out results/demo

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) bench/sim_speed.py
	$(PY) bench/coverage_speed.py

clean:
	rm -rf results runs .pytest_cache
