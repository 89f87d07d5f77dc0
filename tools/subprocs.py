"""Subprocess helpers of the tools that drive real daemons, routers and collectors
(``tools/power_cuts.py``) and of the tests (``tests/support/processes.py``).

Every process gets a log file and is stopped with a timeout; waits poll a condition with a
deadline (never a bare sleep).
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from locomon_edge.zsession import free_port, tcp  # noqa: F401 - the tools' ports and endpoints

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"
PY = sys.executable
LOCOMON_EDGE = str(Path(PY).with_name("locomon-edge"))


class Proc:
    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None):
        self.name = name
        self.argv = argv
        self.log = Path(log_dir) / f"{name}.log"
        self._fh = open(self.log, "ab")
        self.p = subprocess.Popen(argv, stdout=self._fh, stderr=subprocess.STDOUT, cwd=str(ROOT),
                                  env={**os.environ, **(env or {})})

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig=signal.SIGTERM, timeout: float = 30.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._fh.close()
        return self.p.returncode

    def kill(self) -> int:
        return self.stop(signal.SIGKILL, 10)

    def wait(self, timeout: float) -> int:
        rc = self.p.wait(timeout)
        self._fh.close()
        return rc

    def tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def wait_for(pred, timeout_s: float, what: str, period_s: float = 0.1, procs: tuple = ()):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        got = pred()
        if got:
            return got
        for p in procs:
            if not p.alive():
                raise AssertionError(f"{p.name} exited (rc {p.p.returncode}) while waiting for {what}:\n{p.tail()}")
        time.sleep(period_s)
    logs = "\n".join(f"--- {p.name}\n{p.tail()}" for p in procs)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}\n{logs}")


def query(db: Path, sql: str, args: tuple = ()) -> list[tuple]:
    if not Path(db).exists():
        return []
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql, args).fetchall()
    except sqlite3.OperationalError:  # not created yet
        return []
    finally:
        con.close()


def depot_argv(*args: str) -> list[str]:
    """``locomon-edge depot ARGS`` run by this interpreter (no console script needed)."""
    return [PY, "-m", "locomon_edge.cli", "depot", *args]
