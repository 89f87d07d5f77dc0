"""BLAS/LAPACK on one thread while the core builds its matrices.

OpenBLAS splits a product across its threads by rows and columns, and the split changes which
micro-kernel computes an entry (full tiles or edge tiles), so the last bit of a product depends on
the thread count. The kinematics' pseudo-inverses and projections are built with numpy when a
:class:`~locomon_edge.core.MonitoringCore` is created; with one thread everywhere the daemon
(which pins BLAS to one thread before numpy loads), ``analyze``, the tools and the tests build
the same matrices to the bit, and so reach the same estimates. ``threadpoolctl`` changes the
thread count of the BLAS already loaded in this process, for the duration of the block.
"""

from __future__ import annotations

from contextlib import contextmanager

from threadpoolctl import threadpool_limits


@contextmanager
def single_threaded_blas():
    """Run the block with every loaded BLAS limited to one thread (restored after)."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield
