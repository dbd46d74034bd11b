# Sourced by every launch script: finds the repository and the Python that has acoustrap.
# ACOUSTRAP_PYTHON overrides the interpreter; otherwise the repo's .venv, else python3.
ACOUSTRAP_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
if [ -n "${ACOUSTRAP_PYTHON:-}" ]; then PY="$ACOUSTRAP_PYTHON"
elif [ -x "$ACOUSTRAP_ROOT/.venv/bin/python" ]; then PY="$ACOUSTRAP_ROOT/.venv/bin/python"
else PY=python3; fi
cd "$ACOUSTRAP_ROOT" || exit 1
export PYTHONUNBUFFERED=1
# Threaded BLAS only slows the small products of this loop on a shared 2-core machine.
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
