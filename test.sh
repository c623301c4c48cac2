#!/usr/bin/env bash
# Run the linter and the whole test suite (unit and integration: the tests start their own
# redis-server, uvicorn and worker processes). Installs what it needs on first use.
set -euo pipefail
cd "$(dirname "$0")"
. scripts/bootstrap.sh
.venv/bin/ruff check .
# Fill numba's cache once, so the many worker processes the tests start load the kernels
# rather than each compiling them.
.venv/bin/python -m solver kernels
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
