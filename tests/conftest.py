from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(name: str) -> Path:
    """A folder of ../shared/data, or skip the test with the reason."""
    p = SHARED_DATA / name
    if not p.is_dir():
        pytest.skip(f"shared data {p} is absent (real captures live beside the checkout)")
    return p


@pytest.fixture
def pose2sim() -> Path:
    return shared_data("pose2sim_single")


@pytest.fixture
def caliscope() -> Path:
    return shared_data("caliscope_4cam")


@pytest.fixture
def middlebury() -> Path:
    return shared_data("middlebury_temple")


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory):
    """Measured server and F(r) profiles go to a cache of the test run, never the user's."""
    import os

    old = os.environ.get("EDGERECON_CACHE_DIR")
    os.environ["EDGERECON_CACHE_DIR"] = str(tmp_path_factory.mktemp("edgerecon-cache"))
    yield
    if old is None:
        os.environ.pop("EDGERECON_CACHE_DIR", None)
    else:
        os.environ["EDGERECON_CACHE_DIR"] = old
