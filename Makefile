# sitelens: two commands for a new user.
#   make demo   set everything up, synthesise a scene and run the whole job, write a report
#   make test   set everything up and run the tests
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
DEBS   := libusb-1.0-0 chromium
STAMP  := $(VENV)/.installed

.PHONY: setup debs demo test bench clean

setup: debs $(STAMP)

debs:
	@command -v $(PYTHON) >/dev/null || { echo "make: $(PYTHON) not found: install Python 3.11 (Debian: apt-get install python3.11)"; exit 1; }
	@missing=""; for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	$(PYTHON) -c "import ensurepip" 2>/dev/null || missing="$$missing python3.11-venv"; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; if [ "$$(id -u)" != 0 ]; then \
	    command -v sudo >/dev/null || { echo "make: need root or sudo to install:$$missing"; exit 1; }; SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,gabriel,realsense]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/sitelens demo --out demo-output

test: setup
	$(PY) -m pytest -q -p no:cacheprovider

bench: setup
	$(PY) benchmarks/register.py
	$(PY) benchmarks/live.py
	$(PY) benchmarks/volume.py
	$(PY) benchmarks/batch.py
	$(PY) benchmarks/reconstruct.py
	$(PY) benchmarks/progress.py

clean:
	rm -rf $(VENV) demo-output
