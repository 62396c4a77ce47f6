#!/usr/bin/env bash
# The README's main job: record scripted demos of an easy Meta-World task, train a CPU-size 3D policy,
# evaluate it, print the success rate and write an eval video (sets up .venv on first use).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../.ci/setup.sh"
exec .venv/bin/flowpolicies-bench quickstart "$@"
