"""Process tuning of the daemon, in one place. Each hack runs at one fixed moment, and the
callers say so:

- :func:`~locomon_edge._blas.pin_blas_threads`: at ``locomon_edge.cli`` import, before numpy is
  first imported (a BLAS thread pool reads its size once, when numpy loads it); it lives in
  :mod:`locomon_edge._blas` beside the core's one-thread guard, so that ``cli`` needs no app module.
- :func:`keep_scipy_out`: at the start of ``locomon-edge run`` (:mod:`.daemon`), before numba
  is imported.
- :func:`freeze_start_up_objects` and :func:`drop_clean_library_pages`: after the warm-up,
  before READY=1 (``Daemon._start`` in :mod:`.runtime`).
- :func:`malloc_trim`: on the outbox writer thread, after a batch that wrote a raw window
  (:mod:`.outbox`).
"""

from __future__ import annotations

import gc
import os
import sys

MADV_DONTNEED = 4


def keep_scipy_out() -> bool:
    """numba imports ``scipy.linalg`` at its first compile or cache load when scipy is installed
    (for ``np.linalg``/``np.dot`` inside kernels, which the package has none of); in the daemon that
    costs ~17 MiB of RSS and ~0.3 s of start. scipy is a tools/test extra, absent on the vehicle;
    this makes a dev install behave the same. Only in a fresh process (numba not yet imported, so
    in-process callers such as tests keep scipy) and unless ``LOCOMON_ALLOW_SCIPY`` is set.
    A kernel that did need BLAS would then fail to compile with numba's clear error, never run wrong."""
    if "numba" in sys.modules or "scipy" in sys.modules or os.environ.get("LOCOMON_ALLOW_SCIPY"):
        return False
    sys.modules["scipy"] = None  # import scipy -> ImportError
    return True


def freeze_start_up_objects() -> None:
    """Collect, then move every object alive now (numba's ~100k start-up objects) out of the
    collector's reach: no long gen-2 passes over them on the 1 kHz path."""
    gc.collect()
    gc.freeze()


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


def malloc_trim() -> None:
    """Hand freed heap memory back to the OS (glibc): a raw window's npz compression on the writer
    thread left ~19 MiB resident in that thread's malloc arena after it was freed. No-op elsewhere."""
    global _TRIM
    if _TRIM is None:
        try:
            import ctypes

            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):  # not glibc
            _TRIM = False
    if _TRIM:
        _TRIM(0)


_TRIM = None  # libc's malloc_trim once looked up; False where there is none
