"""`python -m fdm`: the `fsitl fdm` command."""

import sys

from gcs_tools.cli import run_module

sys.exit(run_module("fdm"))
