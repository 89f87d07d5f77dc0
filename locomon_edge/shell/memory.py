"""Memory helpers of the daemon: raw windows written without whole copies.

:func:`write_npy` writes an array as a ``.npy`` member (``numpy.lib.format``, version 1.0 header,
what ``np.save`` writes and ``np.load`` reads) straight from the array's own buffer in
``CHUNK_BYTES`` slices; ``numpy.lib.format.write_array`` copies a whole array (up to 16 MiB) into
a temporary ``bytes`` first when the target is not a real file (a zip member is not). A raw window
is 3.5 MB (30 s x 54 channels of int16 counts and the sample index); alarms raised together are
captured together.
"""

from __future__ import annotations

import numpy as np

CHUNK_BYTES = 1 << 18  # 256 KiB per write


def write_npy(f, a) -> None:
    """Write ``a`` (no object dtype) to the binary file-like ``f`` as ``.npy``, without copying it
    (a non-contiguous array is made contiguous first)."""
    a = np.asanyarray(a)
    if a.dtype.hasobject:
        raise ValueError(f"cannot store an array of dtype {a.dtype} without pickling")
    if not (a.flags.c_contiguous or a.flags.f_contiguous):
        a = np.ascontiguousarray(a)
    np.lib.format.write_array_header_1_0(f, np.lib.format.header_data_from_array_1_0(a))
    order = "C" if a.flags.c_contiguous else "F"  # the header says fortran_order for the latter
    flat = memoryview(a.reshape(-1, order=order)).cast("B")
    for i in range(0, len(flat), CHUNK_BYTES):
        f.write(flat[i : i + CHUNK_BYTES])
