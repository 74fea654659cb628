"""models/testbed.py is the code's one copy of the authors' testbed constants: it matches their file."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from edgerecon.models.controller import ControllerConfig
from edgerecon.models.testbed import TESTBED_F, TESTBED_J, TESTBED_W, authors_testbed, load_profile

PAPER = Path(__file__).resolve().parents[3] / "shared" / "paper" / "testbed_profile.toml"


@pytest.mark.shared_data
def test_testbed_profile_is_the_authors_file():
    if not PAPER.is_file():
        pytest.skip(f"{PAPER} not here")
    assert load_profile() == tomllib.loads(PAPER.read_text())


def test_controller_starts_from_the_testbed_and_copies_are_independent():
    cfg = ControllerConfig()
    pf = authors_testbed()
    assert (cfg.w0, cfg.j0, cfg.f) == (TESTBED_W, TESTBED_J, TESTBED_F) == (pf["w"], pf["j"], pf["f"])
    p = load_profile()
    p["servers"][0]["x_max"] = 1
    assert load_profile()["servers"][0]["x_max"] == 10
