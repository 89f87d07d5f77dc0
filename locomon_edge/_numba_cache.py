"""Where numba keeps the package's compiled kernels: one directory per version of the jitted code.

numba's ``cache=True`` checks a cached kernel against its *own* source file only (its mtime and
size). A kernel that calls a jitted function of another module has that function compiled into it
(the fused core kernel has the RLS update, the push kernel the CRC), so after an upgrade that
changed only the callee the cache would go on serving the old code. The package therefore points
numba at ``<base>/numba-<digest>``, the digest taken over every module that imports numba (path and
bytes): any change to jitted code starts from an empty directory, and unchanged code keeps its cache.
``<base>`` is ``NUMBA_CACHE_DIR`` when set (systemd: ``/var/lib/locomon-edge/numba-cache``), else
the package's ``__pycache__``. Runs once, at ``import locomon_edge``, before any kernel is defined.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
PREFIX = "numba-"
_IMPORTS_NUMBA = re.compile(rb"^\s*(?:from|import) numba\b", re.M)  # an import statement, not a mention


def _jitted_sources(root: Path) -> list[tuple[Path, bytes]]:
    """(path, bytes) of the package's modules that import numba, sorted by path (read once)."""
    out = []
    for d, dirs, files in os.walk(root):
        dirs[:] = [x for x in dirs if x != "__pycache__"]
        for f in files:
            if f.endswith(".py"):
                p = Path(d, f)
                text = p.read_bytes()
                if _IMPORTS_NUMBA.search(text):
                    out.append((p, text))
    return sorted(out)


def jitted_modules(root: Path = PACKAGE) -> list[Path]:
    """The package's modules that import numba, sorted by path."""
    return [p for p, _ in _jitted_sources(root)]


def source_digest(root: Path = PACKAGE) -> str:
    """16 hex digits of sha256 over the jitted modules' relative paths and bytes."""
    h = hashlib.sha256()
    for p, text in _jitted_sources(root):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(text)
        h.update(b"\0")
    return h.hexdigest()[:16]


def cache_dir(base: str | os.PathLike | None = None, digest: str | None = None) -> Path:
    """``base/numba-<digest>``; a ``base`` that already is that directory is kept (child processes
    inherit the environment this module set)."""
    digest = digest or source_digest()
    base = Path(base) if base else PACKAGE / "__pycache__"
    name = PREFIX + digest
    return base if base.name == name else base / name


def point_numba_cache() -> Path:
    """Set numba's cache directory for this process and its children (``NUMBA_CACHE_DIR``, and
    numba's config when numba is already imported); returns it."""
    path = cache_dir(os.environ.get("NUMBA_CACHE_DIR") or None)
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    cfg = sys.modules.get("numba.core.config")
    if cfg is not None:
        cfg.CACHE_DIR = str(path)
    return path


def prune_stale(current: Path | None = None) -> list[Path]:
    """Remove the other ``numba-*`` directories beside ``current`` (the caches of code versions no
    longer installed: a vehicle keeps only its own); returns what was removed. Errors are ignored:
    a cache that cannot be removed costs disk space, nothing else."""
    current = Path(current or os.environ.get("NUMBA_CACHE_DIR", ""))
    if not current.name.startswith(PREFIX) or not current.parent.is_dir():
        return []
    gone = []
    for d in current.parent.iterdir():
        if d.is_dir() and d.name.startswith(PREFIX) and d.name != current.name:
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d)
    return gone
