"""Shared pytest fixtures."""

from __future__ import annotations

import pytest

from rads_core.config import RadsConfig


@pytest.fixture
def cfg() -> RadsConfig:
    """The default configuration."""
    return RadsConfig()
