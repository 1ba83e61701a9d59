"""Hypothesis profiles of the property-based bad-input suite.

``ci`` (the default, what ``make test`` / ``.ci/run`` run): derandomized (a
fixed seed, the same cases on every machine), few examples per property, no
example database, no deadline (the shared CI cores are slow and uneven).
``deep`` (``IABEV_HYPOTHESIS_PROFILE=deep``): random seeds and many more
examples, for local runs.
"""
import os

from hypothesis import HealthCheck, settings

_COMMON = dict(deadline=None, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow,
                                      HealthCheck.function_scoped_fixture,
                                      HealthCheck.data_too_large,
                                      HealthCheck.filter_too_much])
settings.register_profile('ci', derandomize=True, max_examples=20, **_COMMON)
settings.register_profile('deep', derandomize=False, max_examples=300,
                          **_COMMON)
settings.load_profile(os.environ.get('IABEV_HYPOTHESIS_PROFILE', 'ci'))
