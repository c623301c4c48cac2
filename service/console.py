"""The `faisceau` console script: one command, dispatching to each package's own CLI.

Imports are lazy so `faisceau submit` works on a client-only install.
"""

from __future__ import annotations

import os
import sys

USAGE = """usage: faisceau COMMAND [ARGS]

commands:
  solve FILE [options]     solve a BAL file locally          (python -m solver solve)
  info FILE                statistics of a BAL file          (python -m solver info)
  devices                  OpenCL devices of this machine    (python -m solver devices)
  kernels                  compile the CPU kernels now       (python -m solver kernels)
  serve                    run the HTTP API                  (python -m service)
  worker                   run a queue worker                (python -m worker)
  submit|follow|status|result|cancel|delete|restart|list ...
                           talk to a server                  (python -m client)
"""


def main(argv: list[str] | None = None) -> int:
    """Dispatch `faisceau COMMAND ...` to the package that owns COMMAND."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command in ("solve", "info", "devices", "kernels"):
        os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")   # as solver/__main__
        from solver.cli import main as solver_main
        return solver_main([command, *rest])
    if command == "serve":
        from service.__main__ import main as serve_main
        return serve_main(rest) or 0
    if command == "worker":
        from worker.__main__ import main as worker_main
        return worker_main(rest) or 0
    if command in ("submit", "follow", "status", "result", "cancel", "delete", "restart",
                   "list"):
        from client.cli import main as client_main
        return client_main([command, *rest])
    print(f"faisceau: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
