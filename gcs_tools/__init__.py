"""gcs_tools."""

import scenarios  # noqa: F401 - first: it sets numpy up before numpy loads

