"""The monitoring core: tick blocks in, parameter estimates out (:class:`MonitoringCore`).

    monitor.py       MonitoringCore: the public API and the staged path, stage by stage
    layout.py        ModuleRuntime (one module of one bogie), its functionals, estimate rows, noise model
    fused.py         FusedStep: the tables, counters and call of the one-call kernel
    fused_kernel.py  the @njit kernels of the fused step and of the estimates
    packed.py        PackedEstimates: every plain estimator solved and read in one call
    state.py         the flat checkpoint form of the state
"""

from .monitor import STATE_VERSION, MonitoringCore

__all__ = ["STATE_VERSION", "MonitoringCore"]
