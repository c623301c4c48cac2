"""`python -m service` (also `faisceau serve`): the API under uvicorn with the
`FAISCEAU_*` settings. Without `FAISCEAU_REDIS_URL` it runs its own redis-server (data in
`FAISCEAU_DATA_DIR`) and an in-process worker; the server stops when the service does."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import uvicorn

from worker.embedded import EmbeddedStoreError
from worker.settings import get_settings

from .app import create_app


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service", description=__doc__)
    parser.add_argument("--host", help="listen address (FAISCEAU_HOST)")
    parser.add_argument("--port", type=int, help="listen port (FAISCEAU_PORT)")
    parser.add_argument("--redis-url", help="queue Redis (FAISCEAU_REDIS_URL); unset: embedded")
    parser.add_argument("--data-dir", type=Path,
                        help="embedded store's directory (FAISCEAU_DATA_DIR)")
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    settings = get_settings().model_copy(update=overrides)
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        app = create_app(settings)
    except EmbeddedStoreError as exc:
        print(f"python -m service: {exc}", file=sys.stderr)
        return 1
    try:
        # uvicorn turns SIGINT and SIGTERM into a shutdown that runs the app's lifespan
        # end (the worker stops, then the embedded redis-server), then re-raises the
        # signal; `close` covers a return without the lifespan's end (a port in use).
        uvicorn.run(app, host=settings.host, port=settings.port,
                    log_level=settings.log_level.lower())
    finally:
        app.state.backend.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
