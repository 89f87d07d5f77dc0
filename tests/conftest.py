"""Fixtures shared by every test folder."""

from __future__ import annotations

import pytest

from tests.support.recordings import simulate_to


@pytest.fixture(scope="session")
def simulated(tmp_path_factory):
    """``simulated(scenario, seconds, layout="recommended")``: the folder of that shipped
    scenario's simulation, made once per test session and shared by the tests that ask for the
    same one (so they must only read it)."""
    made = {}

    def get(scenario: str, seconds: float, layout: str = "recommended"):
        key = (scenario, float(seconds), layout)
        if key not in made:
            made[key] = simulate_to(tmp_path_factory.mktemp(f"{scenario}-{seconds:g}s-{layout}"), *key)
        return made[key]

    return get
