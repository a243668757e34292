"""Suite-wide settings: the hypothesis profiles.

With ``CI`` set in the environment the ``ci`` profile is loaded: derandomised (every run
draws the same examples, so a red CI run is reproducible and a green one is not luck) and
without the example database. ``HYPOTHESIS_PROFILE`` names a profile explicitly.
Elsewhere the default profile draws new examples each run, to keep finding new cases.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev"))
