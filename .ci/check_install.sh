#!/usr/bin/env bash
# make check-install: the package as a user installs it, in fresh virtual environments outside .venv.
#   1. `pip install .` (a real wheel, runtime only, pinned by constraints.txt): torch must not be
#      importable; `orinet --version`, `orinet estimate` on a 10 s CSV, `from service import Estimator`
#      and `orinet serve` answering /health must work from a folder that is not the checkout
#      (.ci/check_wheel.py), with the models shipped inside the wheel.
#   2. The same wheel with every runtime dependency at the lower bound pyproject.toml states
#      (.ci/lower_bounds.py), the wheel check again, then the fast test tier against those versions.
# Usage: .ci/check_install.sh [wheel|lower|all]   (default all)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
WHAT=${1:-all}
PY=${PY:-python3}
WORK=$(mktemp -d -t orinet-check-install.XXXXXX)
trap 'rm -rf "$WORK"' EXIT

fresh_venv() {  # fresh_venv DIR CONSTRAINTS SPEC
  "$PY" -m venv "$1"
  "$1/bin/pip" install -q --upgrade pip
  "$1/bin/pip" install -q -c "$2" "$3"
}

if [ "$WHAT" = wheel ] || [ "$WHAT" = all ]; then
  echo "== check-install: pip install . (constraints.txt)"
  fresh_venv "$WORK/wheel" "$REPO/constraints.txt" "$REPO"
  (cd "$WORK" && "$WORK/wheel/bin/python" "$REPO/.ci/check_wheel.py")
fi

if [ "$WHAT" = lower ] || [ "$WHAT" = all ]; then
  echo "== check-install: pip install '.[test]' with the runtime's lower bounds"
  "$PY" "$REPO/.ci/lower_bounds.py" "$REPO/pyproject.toml" > "$WORK/lower.txt"
  cat "$WORK/lower.txt"
  fresh_venv "$WORK/lower" "$WORK/lower.txt" "$REPO[test]"
  "$WORK/lower/bin/pip" list 2>/dev/null | grep -iE '^(numpy|scipy|fastapi|starlette|uvicorn|pydantic|websockets|onnxruntime|numba) '
  (cd "$WORK" && "$WORK/lower/bin/python" "$REPO/.ci/check_wheel.py")
  # tests from the checkout against the lower-bound versions: the engine, formats and filters, and the
  # WebSocket stream over a real uvicorn (direct frames use uvicorn's sans-I/O protocol). Deprecation
  # warnings of older libraries are not errors here (the project's own pins turn them into errors).
  "$WORK/lower/bin/python" -m pytest -q -p no:cacheprovider -W ignore::DeprecationWarning \
    -W ignore::PendingDeprecationWarning -m "not torch" \
    tests/test_engine.py tests/test_formats.py tests/test_catalogue.py tests/test_quaternion.py \
    tests/test_stream.py tests/test_client.py
fi
echo "check-install: ok"
