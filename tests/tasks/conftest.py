"""Fixtures of the tasks room's tests: the real captures of ../shared/data (skipped with the reason when
absent)."""

from __future__ import annotations

from pathlib import Path

import pytest
from sessionkit import shared_data


@pytest.fixture
def pose2sim() -> Path:
    return shared_data("pose2sim_single")


@pytest.fixture
def caliscope() -> Path:
    return shared_data("caliscope_4cam")


@pytest.fixture
def middlebury() -> Path:
    return shared_data("middlebury_temple")
