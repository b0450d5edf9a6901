#!/usr/bin/env bash
# The README's test command: install the project with its test extras, lint, then run pytest.
# Arguments go to pytest. PYTHON picks the interpreter (default python3, the machine's 3.11);
# .ci/run points it at a venv of a newer Python.
# pytest exits 5 when it collected no test; that is a failure here, never a pass.
set -uo pipefail
cd "$(dirname "$0")/.."
py="${PYTHON:-python3}"
"$py" -m pip install --quiet --disable-pip-version-check -e '.[dev]' || exit 1
"$py" -m ruff check . || exit 1
"$py" -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected: failing" >&2
  exit 1
fi
exit "$rc"
