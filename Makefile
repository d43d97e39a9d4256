# Two entry points (see README.md): `make run` runs the main job, `make test` runs the tests.
# Each creates .venv on first use and installs the package with its dev extras; the install is
# redone only when pyproject.toml changes (stamp file inside .venv).

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.til-install-stamp
NPM_STAMP := frontend/node_modules/.til-npm-stamp
APT    := DEBIAN_FRONTEND=noninteractive apt-get

.PHONY: run ftp75 test bench lint venv docker-compose-cli chromium etp-maps

# til warm first: it compiles (or loads) every numba entry point with a line each, so the console opens ready
run: $(STAMP) $(NPM_STAMP)
	$(BIN)/til warm
	$(BIN)/til serve --data data

ftp75: $(STAMP)
	@mkdir -p out
	$(BIN)/til sim ftp75 --plot out/ftp75.png

test: $(STAMP) $(NPM_STAMP) docker-compose-cli chromium
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/til bench

# the shipped maps/etp/etp_maps.json: the stand-in campaign (deterministic, seeded), then identification
etp-maps: $(STAMP)
	$(BIN)/til etp synth --out data/etp-standin
	$(BIN)/til etp identify data/etp-standin --out maps/etp/etp_maps.json --report maps/etp/identification.png

lint: $(STAMP)
	$(BIN)/ruff check .

venv: $(STAMP)

# bin/pip, not bin/python: a venv that failed half-way (no ensurepip) has python but no pip.
# Debian ships venv's ensurepip in python3-venv; when it is missing we install it (as root) and retry.
$(BIN)/pip:
	@if ! $(PYTHON) -m venv $(VENV); then \
	  rm -rf $(VENV); \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "python3 -m venv failed: installing python3-venv"; \
	    $(APT) install -y python3-venv || { $(APT) update && $(APT) install -y python3-venv; } || exit 1; \
	    $(PYTHON) -m venv $(VENV) || exit 1; \
	  else \
	    echo "python3 -m venv failed: install python3-venv (as root: apt-get install -y python3-venv)" >&2; \
	    exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml | $(BIN)/pip
	$(BIN)/pip install -e '.[dev]'
	@touch $@

# the console's npm packages (uPlot), exactly as package-lock.json pins them
$(NPM_STAMP): frontend/package.json frontend/package-lock.json
	cd frontend && npm ci --no-audit --no-fund
	@touch $@

# the browser tests drive Debian's Chromium through Playwright (never `playwright install`: it downloads)
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    $(APT) install -y chromium >/dev/null || { $(APT) update >/dev/null && $(APT) install -y chromium >/dev/null; }; \
	  else \
	    echo "note: chromium not found and not root; the browser tests will fail (apt-get install -y chromium)"; \
	  fi; }

# docker-compose validates docker-compose.yml in tests/test_repo.py (skipped when it is absent).
# Install it when we are root on Debian; otherwise say so and carry on.
docker-compose-cli:
	@command -v docker-compose >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    $(APT) install -y docker-compose >/dev/null || { $(APT) update >/dev/null && \
	      $(APT) install -y docker-compose >/dev/null; } || \
	      echo "note: could not install docker-compose; the compose check will be skipped"; \
	  else \
	    echo "note: docker-compose not found and not root; the compose check will be skipped" \
	         "(apt-get install -y docker-compose)"; \
	  fi; }
