"""Settings for the whole suite, inherited by every process it starts."""

import os

# Rerun's SDK logs a value it cannot convert as a warning and drops it; in the suite it raises instead,
# in this process and in the recorders, bridges and services the tests start, so a dropped value fails.
os.environ["RERUN_STRICT"] = "1"
