#!/usr/bin/env bash
# The whole test suite, after the set-up it needs (README: "Run the tests").
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
# Lint and format first (seconds): LeRobot's ruff rules, configured in pyproject.toml.
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# One worker per core (pytest-xdist); each test module stays in one worker (tests/conftest.py), so its
# recordings and trainings are made once. Arguments replace the default `tests`, e.g. one file.
# One math thread per worker: two workers with a thread pool each would oversubscribe the cores.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
PYTEST=(.venv/bin/python -m pytest -p no:cacheprovider -q -rs)
[ $# -eq 0 ] || exec "${PYTEST[@]}" -n auto --dist loadgroup "$@"
# The two-process DDP tests run alone after the rest: each launch wants both cores. (Beside other work a
# rank used to hang at exit in gloo's teardown; lerobot_patches.install_ddp_teardown_patch fixes that.)
"${PYTEST[@]}" -n auto --dist loadgroup tests --ignore=tests/production/test_accelerate.py
exec "${PYTEST[@]}" tests/production/test_accelerate.py
