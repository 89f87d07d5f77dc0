"""Shared fixtures of the robustness tests: short simulated recordings (made once per session)
and the daemon's chain run on them (tools/fuzz_frames.Chain)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from locomon_edge.config import load_config
from tests.support.recordings import simulate_to  # noqa: F401 (test_power_cuts imports it from here)


@pytest.fixture(scope="session")
def config():
    return load_config()


@pytest.fixture(scope="session")
def fault_free(tmp_path_factory) -> Path:
    """30 s of the fault-free scenario (recommended layout): recording.blf, channels.npz, truth."""
    return simulate_to(tmp_path_factory.mktemp("ff30"), "fault-free", 30)


@pytest.fixture(scope="session")
def fault_free_frames(fault_free):
    from locomon_edge.frames import read_frames

    return read_frames(fault_free / "recording.blf")


@pytest.fixture(scope="session")
def clean_run(config, fault_free_frames):
    from fuzz_frames import run_chain

    return run_chain(config, fault_free_frames)


def strong(result, max_std_pct: float = 0.5) -> dict:
    """(bogie, module, name) -> estimate of the settled identifiable estimates whose own std is
    below ``max_std_pct`` % of nominal (the ones a 1 % comparison can be made on at this length)."""
    return {k: e for k, e in result.estimate_table().items()
            if e.settled and e.identifiable and e.reference and np.isfinite(e.std)
            and 100.0 * e.std / abs(e.reference) < max_std_pct}


def change_pct(a, b) -> float:
    return 100.0 * abs(b.estimate - a.estimate) / abs(a.reference)
