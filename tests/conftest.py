"""Fixtures every room's tests share: a private cache for measured profiles. Per-room fixtures live in
`tests/<room>/conftest.py`; helpers any test imports (`shared_data`, small sessions) in
`tests/sessionkit.py`."""

from __future__ import annotations

import pytest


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
