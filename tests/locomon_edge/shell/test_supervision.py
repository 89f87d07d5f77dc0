"""The daemon's task supervision and lifetimes, in process: a critical task that fails ends the
daemon with a fatal message and exit 1, after everything opened was released; and the Zenoh link
logs what fails to close instead of swallowing it."""

from __future__ import annotations

import asyncio
import logging

from locomon_edge.config import load_config
from locomon_edge.shell import runtime
from locomon_edge.shell.runtime import Daemon, Options
from locomon_edge.shell.zenoh_link import ZenohLink

from .conftest import free_port


class BrokenSource:
    """A frame source whose run fails at once (``open``/``close`` recorded)."""

    kind = "socketcan"
    done = False

    def __init__(self, events: list):
        self.events = events

    def open(self, loop) -> bool:
        self.events.append("open")
        return True

    async def run(self) -> None:
        await asyncio.sleep(0.05)
        raise RuntimeError("socket vanished")

    def check(self) -> None:
        pass

    def add_health(self, body: dict) -> None:
        pass

    def describe(self) -> str:
        return "broken0"

    def close(self) -> None:
        self.events.append("close")


class SilentSource(BrokenSource):
    async def run(self) -> None:
        await asyncio.get_running_loop().create_future()


def _daemon(tmp_path, monkeypatch, source) -> Daemon:
    cfg = load_config()
    d = Daemon(cfg, cfg.shell.with_state_dir(tmp_path), Options(listen=[f"tcp/127.0.0.1:{free_port()}"], fresh=True))
    monkeypatch.setattr(d, "_make_sources", lambda: [source])
    monkeypatch.setattr(runtime, "clock_synchronised", lambda: True)
    return d


def test_a_failing_source_is_fatal_and_everything_is_released(tmp_path, monkeypatch, caplog):
    events: list = []
    d = _daemon(tmp_path, monkeypatch, BrokenSource(events))
    with caplog.at_level(logging.INFO, logger="locomon_edge.daemon"):
        rc = asyncio.run(asyncio.wait_for(d.run(), 300))
    assert rc == 1
    assert d.fatal == "source broken0 failed (RuntimeError: socket vanished)"
    assert any(r.levelno == logging.CRITICAL and r.getMessage().startswith("fatal: source broken0")
               for r in caplog.records)
    assert events == ["open", "close"]
    assert d.link._closed and (tmp_path / "checkpoint.npz").exists()  # released, last checkpoint written
    assert caplog.records[-1].getMessage() == "stopped"


def test_processing_that_keeps_failing_is_fatal(tmp_path, monkeypatch, caplog):
    d = _daemon(tmp_path, monkeypatch, SilentSource([]))

    def fail(*a, **k):
        raise ValueError("bad block")

    async def main():
        task = asyncio.ensure_future(d.run())
        while d.pipeline is None or d.queries is None:
            await asyncio.sleep(0.05)
        d.pipeline.push = fail
        for _ in range(50):
            d.on_frames([], None)
        return await asyncio.wait_for(task, 60)

    with caplog.at_level(logging.INFO, logger="locomon_edge.daemon"):
        rc = asyncio.run(main())
    assert rc == 1 and d.processing_errors == 50
    assert any(r.getMessage() == "fatal: processing keeps failing; stopping" for r in caplog.records)


def test_zenoh_link_close_logs_what_failed(caplog):
    class Declared:
        def __init__(self, fail):
            self.fail = fail

        def undeclare(self):
            if self.fail:
                raise RuntimeError("gone")

    class Session:
        closed = 0

        def close(self):
            Session.closed += 1
            raise RuntimeError("session broken")

    link = ZenohLink.__new__(ZenohLink)  # no session opened: the parts close() touches
    link.session, link._publishers, link._closed = Session(), {}, False
    link._declared = [("locomon/x/a", Declared(False)), ("locomon/x/b", Declared(True))]
    with caplog.at_level(logging.WARNING, logger="locomon_edge.shell.zenoh_link"):
        with link:
            pass
        link.close()  # idempotent
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert msgs == ["zenoh: undeclaring the Declared on locomon/x/b failed: gone",
                    "zenoh: closing the session failed: session broken"]
    assert Session.closed == 1
