"""`python -m solver`.

The process ends with `os._exit` once its output is flushed: the interpreter's teardown
(freeing every module and object of numpy, pydantic and the solver) took 40-90 ms, a
tenth of a whole Ladybug solve, and does nothing a user sees. `main` returns an exit code
for every outcome and closes the files it writes, so nothing is left to flush but the
standard streams and logging's handlers.
"""

import os
import sys

# The command line runs no pydantic plugins; looking for them reads every installed
# package's metadata, the largest part of pydantic's start-up.
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")

from .cli import main  # noqa: E402


def _flushed(code: int) -> int:
    """Flush what the process still holds for its output; the exit code to end with."""
    if "logging" in sys.modules:
        sys.modules["logging"].shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except BrokenPipeError:  # the reader went away (`... | head`): not an error
            pass
        except OSError:
            code = code or 2
    return code


os._exit(_flushed(main()))
