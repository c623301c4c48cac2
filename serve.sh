#!/usr/bin/env bash
# Run the Faisceau service: http://127.0.0.1:8000 (FAISCEAU_HOST, FAISCEAU_PORT). Unless
# FAISCEAU_REDIS_URL is set, it runs its own redis-server and an in-process worker, with its
# jobs kept in FAISCEAU_DATA_DIR (default ~/.local/share/faisceau) across restarts.
# Installs what it needs on first use.
set -euo pipefail
cd "$(dirname "$0")"
. scripts/bootstrap.sh
exec .venv/bin/python -m service "$@"
