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



MADV_DONTNEED = 4


def drop_clean_library_pages(name: str = "libllvmlite") -> int:
    """Unmap from this process the resident pages of the read-only, never-written mappings of the
    shared libraries whose path contains ``name`` (default LLVM: it is used only to compile or load
    numba kernels, so after the warm-up its ~66 MiB of code pages are dead weight in RSS).

    Safe by construction: only a mapping without write permission and without a single anonymous
    (copy-on-write) page is touched, so every page is an unmodified page of the file; ``madvise
    (MADV_DONTNEED)`` drops this process's reference and a later use reads the page back from the
    page cache (a minor fault). Returns the resident bytes so dropped (0 if not Linux)."""
    import ctypes
    import ctypes.util

    try:
        with open("/proc/self/smaps") as f:
            text = f.read()
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        madvise = libc.madvise
    except (OSError, AttributeError):
        return 0
    madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    madvise.restype = ctypes.c_int
    maps, cur = [], None
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 5 and "-" in parts[0] and not parts[0].endswith(":"):
            cur = {"range": parts[0], "perms": parts[1], "path": parts[5] if len(parts) > 5 else "", "anon": None,
                   "rss": 0}
            maps.append(cur)
        elif cur is not None and parts and parts[0] == "Anonymous:":
            cur["anon"] = int(parts[1])
        elif cur is not None and parts and parts[0] == "Rss:":
            cur["rss"] = int(parts[1]) * 1024
    total = 0
    for m in maps:
        if name not in m["path"] or "w" in m["perms"] or m["anon"] != 0:
            continue
        lo, hi = (int(x, 16) for x in m["range"].split("-"))
        if madvise(lo, hi - lo, MADV_DONTNEED) == 0:
            total += m["rss"]
    return total

