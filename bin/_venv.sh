# Sourced by bin/* : make sure .venv exists with the project installed, then activate it.
# Re-installs only when pyproject.toml is newer than the marker, so repeated runs start at once.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${SWARM_SITL_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "swarm-sitl needs Python >= 3.11 (found: $("$PY" --version 2>&1)); set PYTHON=/path/to/python3.11" >&2
  exit 2
fi
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
MARK="$VENV/.swarm-sitl-installed-${SWARM_SITL_EXTRAS:-base}"
if [ ! -f "$MARK" ] || [ "$ROOT/pyproject.toml" -nt "$MARK" ]; then
  "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
  if [ "${SWARM_SITL_EXTRAS:-base}" = "test" ]; then
    "$VENV/bin/python" -m pip install -q -e "$ROOT[test]"
  else
    "$VENV/bin/python" -m pip install -q -e "$ROOT"
  fi
  touch "$MARK"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"
cd "$ROOT"
