"""`python -m solver`."""

import os
import sys

# The command line runs no pydantic plugins; looking for them reads every installed
# package's metadata, the largest part of pydantic's start-up.
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")

from .cli import main  # noqa: E402

sys.exit(main())
