"""`python -m fdm`: the `fsitl fdm` command."""

import sys

from fdm.cli import main

sys.exit(main())
