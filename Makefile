# The README's two commands. Both set up .venv if it is missing, with one idempotent install of
# every extra (runtime + train + test), pinned by constraints.txt.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: serve test lint venv bench clean replicas

$(STAMP): pyproject.toml constraints.txt
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -c constraints.txt -e '.[train,test]'
	touch $(STAMP)

venv: $(STAMP)

serve: $(STAMP)
	exec $(VENV)/bin/orinet serve --host $${HOST:-127.0.0.1} --port $${PORT:-8000}

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

# Three replicas behind HAProxy sharing a Redis, on loopback (needs the redis-server and haproxy packages).
replicas: $(STAMP)
	PYTHONPATH=. $(VENV)/bin/python benchmarks/replicas.py up --replicas $${REPLICAS:-3}

lint: $(STAMP)
	$(VENV)/bin/ruff check service training export tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
