"""locomon_edge: on-board condition monitoring of locomotive bogie suspensions.

Method: Liu & Bevan 2025 (Machines 13(8) 719) — recursive least squares on the bogie
frame's force balance, fed from accelerometers through geometry, filtering and integration.
"""

from ._numba_cache import point_numba_cache

__version__ = "0.1.0"

# before any kernel is defined: numba's cache is one directory per version of the jitted code
# (a cached kernel is checked against its own file only; see _numba_cache)
NUMBA_CACHE_DIR = point_numba_cache()
