# Set-up and the two commands the README gives: `make demo` and `make test`.
# Each creates the virtual environment and installs what it needs on a fresh machine.
VENV ?= .venv
STAMP := $(VENV)/.ssod-installed

.PHONY: demo test lint

demo: $(STAMP)
	$(VENV)/bin/ssod demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check mapping perception discovery tools tests
	$(VENV)/bin/ruff format --check mapping perception discovery tools tests

$(STAMP): pyproject.toml
	@# Open3D loads libusb-1.0 at import time; install it where it is missing and we are root.
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing libusb-1.0-0 with apt (Open3D needs it)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	  else \
	    echo "Open3D needs the system library libusb-1.0-0: sudo apt-get install libusb-1.0-0" >&2; \
	    exit 1; \
	  fi; \
	fi
	test -x $(VENV)/bin/python || python3 -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -e '.[test]'
	touch $@
