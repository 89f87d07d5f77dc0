"""locomon_edge._numba_cache: one numba cache directory per version of the jitted code, so a kernel
that inlined another module's jitted function never runs that function's old code after an upgrade."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from locomon_edge import _numba_cache as nc

ROOT = Path(__file__).resolve().parents[2]


def _package(tmp: Path, callee_body: str) -> Path:
    pkg = tmp / "pkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "callee.py").write_text(textwrap.dedent(f"""
        from numba import njit

        @njit(cache=True)
        def f(x):
            return {callee_body}
    """))
    (pkg / "caller.py").write_text(textwrap.dedent("""
        from numba import njit
        from .callee import f

        @njit(cache=True)
        def g(x):
            return f(x) * 10
    """))
    (pkg / "plain.py").write_text("X = 1\n")
    return pkg


_RUN = """
from pathlib import Path
from locomon_edge import _numba_cache as nc
import numba.core.config as cfg
cfg.CACHE_DIR = str(nc.cache_dir({base!r}, nc.source_digest(Path({tmp!r}) / "pkg")))
from pkg.caller import g
print(g(1))
"""


def _run(tmp: Path, base: Path) -> int:
    code = _RUN.format(tmp=str(tmp), base=str(base))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp), str(ROOT)])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    return int(out.stdout.split()[-1])


def test_a_changed_callee_reaches_the_cached_caller(tmp_path):
    base = tmp_path / "cache"
    _package(tmp_path, "x + 1")
    assert _run(tmp_path, base) == 20
    assert _run(tmp_path, base) == 20  # from the cache
    _package(tmp_path, "x + 2")  # only the callee's module changes; the caller's file is untouched
    assert _run(tmp_path, base) == 30
    assert len([d for d in base.iterdir() if d.name.startswith(nc.PREFIX)]) == 2


def test_digest_follows_jitted_modules_only(tmp_path):
    pkg = _package(tmp_path, "x + 1")
    d0 = nc.source_digest(pkg)
    assert [p.name for p in nc.jitted_modules(pkg)] == ["callee.py", "caller.py"]
    (pkg / "plain.py").write_text('X = 2  # speaks of "from numba" and b"import numba" without importing it\n')
    assert nc.source_digest(pkg) == d0
    assert [p.name for p in nc.jitted_modules(pkg)] == ["callee.py", "caller.py"]
    (pkg / "callee.py").write_text((pkg / "callee.py").read_text() + "\n# comment\n")
    assert nc.source_digest(pkg) != d0
    cache = pkg / "__pycache__"
    cache.mkdir()
    (cache / "junk.py").write_text("import numba\n")  # never looked at
    assert [p.name for p in nc.jitted_modules(pkg)] == ["callee.py", "caller.py"]


def test_cache_dir_is_stable_for_child_processes(tmp_path):
    d = nc.cache_dir(tmp_path, "abc")
    assert d == tmp_path / "numba-abc"
    assert nc.cache_dir(d, "abc") == d  # a child inherits NUMBA_CACHE_DIR already pointing there
    assert nc.cache_dir(None, "abc") == nc.PACKAGE / "__pycache__" / "numba-abc"


def test_import_points_numba_under_the_given_base(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    code = "import locomon_edge, numba.core.config as c, os; print(c.CACHE_DIR); print(os.environ['NUMBA_CACHE_DIR'])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    want = str(tmp_path / (nc.PREFIX + nc.source_digest()))
    assert out.stdout.split() == [want, want]


def test_prune_keeps_only_the_current_version(tmp_path):
    for name in ("numba-old1", "numba-old2", "numba-cur", "dbc"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "x.nbi").write_text("x")
    gone = nc.prune_stale(tmp_path / "numba-cur")
    assert sorted(p.name for p in gone) == ["numba-old1", "numba-old2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dbc", "numba-cur"]
    assert nc.prune_stale(tmp_path / "not-a-numba-dir") == []
