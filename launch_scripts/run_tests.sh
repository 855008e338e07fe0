#!/usr/bin/env bash
# Runs the test suite inside the project environment (loopback DDS). Extra args go to pytest.
# pytest's exit status 5 ("no tests collected") is reported and treated as a failure only when
# tests were expected: a run filtered down to nothing by -k is not an error.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
# shellcheck disable=SC1091
. "$ROOT/launch_scripts/env.sh"
python -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "run_tests: pytest collected no tests" >&2
  if [ "$#" -eq 0 ]; then exit 1; fi
  exit 0
fi
exit "$rc"
