# Two commands for a fresh clone (only Python 3.11 needed):
#   make demo   -> set up .venv and run the main job
#   make test   -> set up .venv, lint, run the whole test suite
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: venv demo bench test lint clean browser

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -r requirements.txt
	$(BIN)/pip install -q --no-deps --no-build-isolation -e .
	touch $@

venv: $(STAMP)

demo: venv
	$(BIN)/biview-touch demo

bench: venv
	$(BIN)/biview-touch bench

lint: venv
	$(BIN)/ruff check .

# pytest exit code 5 means "no tests collected": that is a failure here, never a success.
# --durations=20 lists the slowest tests at the end of every run (where the suite's time goes).
# Two pytest-xdist workers (one per core; DDS tests spend most of their time waiting), whole files per
# worker (--dist loadfile: a module's fixtures are built once); PYTEST_WORKERS=0 runs in this process.
PYTEST_WORKERS ?= 2
test: lint browser
	$(BIN)/python -m pytest -q -rs --durations=20 -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS) test; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

# headless Chromium for the browser-view tests (test/test_view.py): installed with apt where it is missing and
# this runs as root (CI on a fresh machine); never fails the build -- without it those tests skip, saying why.
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; }; }; } || \
	  echo "chromium not installed (no apt-get / not root): the browser tests will skip"

clean:
	rm -rf $(VENV) build .ros_home .pytest_cache *.egg-info
