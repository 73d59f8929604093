"""Shared test configuration: the hypothesis profiles.

``ci`` (the default) keeps the property tests small (30 examples, no deadline) so that the
suite stays fast; ``large`` (500 examples) is for a run by hand:
``HYPOTHESIS_PROFILE=large python -m pytest tests/test_filter_properties.py``.
"""

import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=30, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("large", max_examples=500, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
