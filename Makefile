# The README's two commands. Both set up .venv if it is missing, with one idempotent install of
# every extra (runtime + train + test), pinned by constraints.txt.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: serve test test-fast check-install lint venv bench clean replicas train-paper save-paper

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

# The tier a developer runs often (~3 min): no real server, no real recordings, no torch, no training
# (the markers are applied by tests/conftest.py).
FAST := not slow and not server and not euroc and not torch and not train
test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m "$(FAST)"

# The package as a user installs it, in fresh venvs: the wheel with its models and no torch, then every
# runtime dependency at its stated lower bound (.ci/check_install.sh; CI runs it, make test does not).
check-install:
	PY=$(PY) bash .ci/check_install.sh

# Three replicas behind HAProxy sharing a Redis, on loopback (needs the redis-server and haproxy packages).
replicas: $(STAMP)
	PYTHONPATH=. $(VENV)/bin/python benchmarks/replicas.py up --replicas $${REPLICAS:-3}

# The paper-size OriNet (Table II; its dropout schedule decides the end, not a time limit),
# trained in the background on one thread, resumable. Its checkpoints travel with the code in
# training/checkpoints/orinet-paper/: `make save-paper` after stopping it (kill PID), commit them, and
# `make train-paper` on the next machine restores them and resumes. Log: runs/orinet-paper.log.
PAPER_RUN := runs/orinet-paper
PAPER_KEEP := training/checkpoints/orinet-paper
train-paper: $(STAMP)
	$(VENV)/bin/python -m training.carry restore $(PAPER_KEEP) $(PAPER_RUN)
	nohup $(VENV)/bin/orinet train --preset paper --variant paper --out $(PAPER_RUN) --threads 1 \
	  --max-minutes 900 --no-progress $$(test -f $(PAPER_RUN)/last.pt && echo --resume) \
	  >> runs/orinet-paper.log 2>&1 & echo "training in the background: pid $$!, log runs/orinet-paper.log"

save-paper: $(STAMP)
	$(VENV)/bin/python -m training.carry save $(PAPER_RUN) $(PAPER_KEEP)

lint: $(STAMP)
	$(VENV)/bin/ruff check service training export tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
