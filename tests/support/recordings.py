"""Short recordings of the shipped scenarios, simulated for the tests (tools/simulator)."""

from __future__ import annotations

from pathlib import Path

from locomon_edge.config import DEFAULT_CONFIG


def simulate_to(out: Path, scenario: str, seconds: float, layout: str = "recommended") -> Path:
    """Simulate ``config/scenarios/<scenario>.yaml`` for ``seconds`` with sensor ``layout`` into
    ``out``; returns ``out`` (recording.blf, channels.npz, truth files, commissioning.yaml)."""
    from simulator.run import simulate, write_outputs
    from simulator.scenario import load_scenario

    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / f"{scenario}.yaml",
                        {"duration_s": seconds, "layout": layout})
    write_outputs(simulate(scn, progress=False), out, progress=False)
    return out
