"""`python -m fdm`: the `fsitl fdm` command."""

import os
import sys

from fdm.cli import main

code = main()
# Leave without the interpreter's teardown (~0.25 s of CPU cleaning up numpy, scipy, pydantic
# modules): `fsitl run` stops its children together, and on a loaded machine that teardown
# was most of the time they took to go. Nothing is left to clean: no file is open for
# writing, the sockets close with the process.
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)
