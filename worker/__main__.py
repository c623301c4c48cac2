"""`python -m worker` (also `faisceau worker`): one RQ worker on the Redis of
`FAISCEAU_REDIS_URL`; start as many as you like, on any host that reaches that Redis."""

from __future__ import annotations

import argparse
import logging
import sys

from .process import serve
from .registration import NameInUse
from .settings import configure, get_settings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m worker", description=__doc__)
    parser.add_argument("--redis-url", help="queue Redis (FAISCEAU_REDIS_URL)")
    parser.add_argument("--name", dest="worker_name", help="advertised name (FAISCEAU_WORKER_NAME)")
    parser.add_argument("--queue", help="queue name (FAISCEAU_QUEUE)")
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    settings = get_settings().model_copy(update=overrides)
    configure(settings)
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        serve(settings)
    except NameInUse as exc:
        print(f"python -m worker: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
