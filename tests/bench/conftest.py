"""Fixtures for the bench tests."""

from __future__ import annotations

import pytest
from bench_fixtures import SMALL_TOML

from calibrate.campaign import loads


@pytest.fixture
def small_campaign():
    return loads(SMALL_TOML, source="small.toml")
