#!/usr/bin/env bash
# The README's test command: install the project with its test extras, lint, then run pytest.
# pytest exits 5 when it collected no test; that is a failure here, never a pass.
set -uo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -e '.[dev]' || exit 1
python3 -m ruff check . || exit 1
python3 -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected: failing" >&2
  exit 1
fi
exit "$rc"
