# Sourced by bin/demo and bin/test: make sure .venv exists and holds this project, installed
# editable with its test extra. Reinstalls only when pyproject.toml changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.cvmljax-installed"
PYTHON="${PYTHON:-python3}"

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "cvmljax needs Python >= 3.11; '$PYTHON' is $("$PYTHON" --version 2>&1)." >&2
    echo "Set PYTHON=/path/to/python3.11 and re-run." >&2
    exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi
want="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
have="$(cat "$STAMP" 2>/dev/null || true)"
if [ "$want" != "$have" ] || ! "$VENV/bin/python" -c 'import cvmljax, data_prep' 2>/dev/null; then
    echo "[setup] installing cvmljax and its dependencies into .venv (first run: a few minutes)"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    # pip byte-compiles every installed file on one core (~40 s of the ~65 s install on a 2-core
    # machine); compileall does it on every core (~20 s). Python may not write bytecode itself
    # (PYTHONDONTWRITEBYTECODE), so it is compiled here. Its exit status is not checked: some
    # packages ship files of other Python versions that never compile (pip skips them too).
    "$VENV/bin/python" -m pip install --quiet --no-compile -e "$ROOT[test]"
    site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    "$VENV/bin/python" -m compileall -q -j 0 "$site" >/dev/null 2>&1 || true
    echo "$want" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
