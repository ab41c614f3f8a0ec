#!/usr/bin/env bash
# fcswarm's developer entry point. Needs only python3 (3.11+); creates ./.venv on first use.
#
#   ./dev.sh run     set up, then run the main job: experiment1 as separate processes (writes runs/...)
#   ./dev.sh test    set up, then lint (ruff), format check, type check (mypy, strict, on every package) and pytest
#   ./dev.sh bench   set up, then print the reference runner's throughput table
#
# FCSWARM_VENV=DIR chooses another virtual environment folder.
set -euo pipefail
cd "$(dirname "$0")"
# Python caches compiled modules in __pycache__/ unless told not to; the suite and a launch start many
# processes, and each would otherwise compile fcswarm from source again (about 0.2 s of CPU apiece)
unset PYTHONDONTWRITEBYTECODE
venv="${FCSWARM_VENV:-.venv}"

setup() {
    if [ ! -x "$venv/bin/python" ]; then
        echo "dev.sh: creating virtual environment $venv" >&2
        python3 -m venv "$venv"
    fi
    # reinstall when pyproject.toml changed since the last install
    if [ ! -f "$venv/.fcswarm-installed" ] || [ pyproject.toml -nt "$venv/.fcswarm-installed" ]; then
        echo "dev.sh: installing fcswarm with its test, hardware and view extras into $venv" >&2
        "$venv/bin/python" -m pip install --quiet --upgrade pip
        "$venv/bin/python" -m pip install --quiet -e ".[test,hw,view]"
        # MAVProxy for the ground-station test (tests/integration/test_gcs.py), without the map and video
        # libraries it pulls in (opencv, vtk: hundreds of MB) that a headless MAVProxy never loads
        "$venv/bin/python" -m pip install --quiet --no-deps "MAVProxy==1.8.75" "pyserial==3.5"
        touch "$venv/.fcswarm-installed"
    fi
}

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
    run)
        setup
        exec "$venv/bin/fcswarm" launch experiment1 "$@"
        ;;
    test)
        setup
        "$venv/bin/ruff" check .
        "$venv/bin/ruff" format --check .
        "$venv/bin/mypy"
        exec "$venv/bin/python" -m pytest "$@"
        ;;
    bench)
        setup
        exec "$venv/bin/fcswarm" bench "$@"
        ;;
    *)
        sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'
        exit 2
        ;;
esac
