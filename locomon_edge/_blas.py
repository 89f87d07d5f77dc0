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

import os
from contextlib import contextmanager

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def pin_blas_threads() -> None:
    """One BLAS thread for the whole process, unless the environment already says otherwise: the
    core's small matrix products must not wake a thread pool (on a loaded 2-core machine its
    threads stalled them by an order of magnitude). Must run before numpy is first imported (a
    BLAS reads its thread count once, when it is loaded); ``locomon_edge.cli`` calls it first."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


@contextmanager
def single_threaded_blas():
    """Run the block with every loaded BLAS limited to one thread (restored after)."""
    from threadpoolctl import threadpool_limits  # not at import: cli imports this module first

    with threadpool_limits(limits=1, user_api="blas"):
        yield
