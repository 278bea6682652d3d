"""Test-suite configuration.

Under CI (``CI`` set, as ``.ci/run`` is run) hypothesis derandomises its examples, so a run
on a fresh clone is reproducible; locally it explores new examples each run.
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
