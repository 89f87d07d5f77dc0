"""Simulated vehicles that speak the daemon's wire protocol (:mod:`locomon_edge.protocol`) without
its core: the load of ``tools/fleet_sim.py`` and of the cab and depot tests."""

from .vehicles import SOFTWARE_VERSION, SimVehicle, estimate_template

__all__ = ["SOFTWARE_VERSION", "SimVehicle", "estimate_template"]
