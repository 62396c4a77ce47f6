#!/usr/bin/env bash
# The README's main job on its embedded default; sets up .venv on first use.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../.ci/setup.sh"
.venv/bin/flowpolicies-record --env.type=metaworld_3d --env.task=drawer-open-v3 --num_episodes=2 \
    --dataset.repo_id=local/quickstart_drawer --dataset.root=outputs/datasets/quickstart_drawer --overwrite=true "$@"
