"""The batch engine: fdm's engine core and agent's controllers in one process, no sockets."""

import scenarios  # noqa: F401 - first: it sets numpy up before numpy loads

