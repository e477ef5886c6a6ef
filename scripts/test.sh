#!/usr/bin/env bash
# Run the test suite in the project venv (created and installed on first use).
#   scripts/test.sh                 default suite (fast tests, about 6 minutes on 2 CPU cores)
#   scripts/test.sh -m slow         the slow end-to-end tests (about 2 minutes)
#   scripts/test.sh -m ""           everything
# Extra arguments go to pytest. Exits non-zero when no test was collected.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="$("$repo/scripts/setup_env.sh")"
cd "$repo"
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
set +e
"$py" -m pytest "$@"
rc=$?
set -e
if [[ $rc -eq 5 ]]; then
    echo "test.sh: pytest collected no tests: failing" >&2
    exit 1
fi
exit $rc
