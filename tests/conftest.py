"""Shared pytest fixtures and the hypothesis profiles.

Property tests run without hypothesis' per-example deadline (a 2-core machine shared with
browsers and servers makes wall-clock deadlines flaky; tests never assert timings). On CI
(``CI`` set) examples are also derandomised, so a green run is reproducible.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

from rads_core.config import RadsConfig

settings.register_profile("rads", deadline=None)
settings.register_profile("ci", deadline=None, derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "rads")


@pytest.fixture
def cfg() -> RadsConfig:
    """The default configuration."""
    return RadsConfig()
