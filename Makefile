# Two entry points (see README): `make demo` runs the paper's example, `make test` the tests.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: demo test venv clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade --quiet pip

$(VENV)/.installed-demo: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $@

# the Ray tests (tests/test_executor.py) run when Ray installs; if it cannot be installed
# (no wheel for this platform or Python), the install falls back to .[test] and they skip
$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e ".[test,distributed]" || $(BIN)/pip install --quiet -e ".[test]"
	touch $@

venv: $(VENV)/.installed-test

demo: $(VENV)/.installed-demo
	$(BIN)/jaxverify reproduce --quick --out $(OUT)/reproduce
	$(BIN)/jaxverify simulate --scheme etc --x0 0.19,3.5 --steps 800 --vartheta 4,3,2,1 \
	    --eps1 0.003 --eps2 0.002 --mu 0.05 --g 500 --alpha0 0 --xi1 "1,0;0,1" --xi2 "1,0;0,1" \
	    --umax 0.7 --json $(OUT)/simulate_etc.json --plot $(OUT)/simulate_etc.png
	$(BIN)/jaxverify check $(OUT)/reproduce/certificates/cert_etc_sound.json
	$(BIN)/jaxverify simulate --certificate $(OUT)/reproduce/certificates/cert_etc_sound.json \
	    --x0 0.3,0.5 --steps 2000 --vartheta 1,2,3,4,5 --json $(OUT)/simulate_etc_sound_xi.json \
	    --plot $(OUT)/simulate_etc_sound_xi.png
	$(BIN)/jaxverify validate --certificate $(OUT)/reproduce/certificates/cert_etc_sound.json \
	    --samples 20000 --steps 2000 --grid 101 --json $(OUT)/validate_etc_sound.json \
	    --plot $(OUT)/validate_etc_sound.png

# pytest exits 5 when it collects no tests: that is a failure here. --durations: the 30 slowest
# tests in the log (the suite is kept well under 30 minutes; they are what to trim first).
test: $(VENV)/.installed-test
	$(BIN)/python -m pytest -q --durations=30; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

clean:
	rm -rf $(VENV) $(OUT)
