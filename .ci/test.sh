#!/usr/bin/env bash
# The whole test suite, after the set-up it needs (README: "Run the tests").
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
# Lint and format first (seconds): LeRobot's ruff rules, configured in pyproject.toml.
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -p no:cacheprovider -q -rs tests "$@"
