#!/usr/bin/env bash
# Create (or reuse) the project's Python 3.12 venv and install the project into it when needed.
# Sourced or run by scripts/test.sh and scripts/quickstart.sh; prints the venv's python on stdout.
#
#   GRALP_VENV   venv location (default: <repo>/.venv)
#   PYTHON       a Python 3.12 interpreter to build the venv with (default: python3.12 on PATH, else
#                the newest $(pyenv root)/versions/3.12.*)
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${GRALP_VENV:-$repo/.venv}"

is_py312() { "$1" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' >/dev/null 2>&1; }

find_python() {
    if [[ -n "${PYTHON:-}" ]]; then
        is_py312 "$PYTHON" || { echo "setup_env: PYTHON=$PYTHON is not Python 3.12" >&2; return 1; }
        echo "$PYTHON"; return 0
    fi
    if command -v python3.12 >/dev/null 2>&1 && is_py312 python3.12; then
        command -v python3.12; return 0
    fi
    if command -v pyenv >/dev/null 2>&1; then
        local cand
        for cand in $(ls -d "$(pyenv root)"/versions/3.12.* 2>/dev/null | sort -V -r); do
            if is_py312 "$cand/bin/python"; then echo "$cand/bin/python"; return 0; fi
        done
    fi
    echo "setup_env: no Python 3.12 found (lerobot 0.6 needs it): install python3.12 or set PYTHON=/path/to/python3.12" >&2
    return 1
}

if [[ ! -x "$venv/bin/python" ]] || ! is_py312 "$venv/bin/python"; then
    py="$(find_python)"
    echo "setup_env: creating venv $venv with $py" >&2
    rm -rf "$venv"
    "$py" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --upgrade pip >&2
fi

# Reinstall when pyproject.toml changed since the last install (or nothing was installed yet).
stamp="$venv/.gralp-install-stamp"
want="$(sha256sum "$repo/pyproject.toml" | cut -d' ' -f1)"
if [[ ! -f "$stamp" ]] || [[ "$(cat "$stamp")" != "$want" ]] || ! "$venv/bin/python" -c 'import lerobot_policy_gralp' >/dev/null 2>&1; then
    echo "setup_env: installing the project into $venv (first time: several minutes, torch is large)" >&2
    "$venv/bin/python" -m pip install --quiet -e "$repo[test,metaworld]" >&2
    echo "$want" > "$stamp"
fi
echo "$venv/bin/python"
