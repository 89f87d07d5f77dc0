"""A daemon built for in-process tests: its chain, outbox and health state, no buses, no Zenoh
session, no event loop running (callers drive ``on_frames``, ``_publish_event``, ``health``)."""

from __future__ import annotations

from pathlib import Path

from locomon_edge.shell.outbox import Outbox
from locomon_edge.shell.runtime import Daemon, Options


def offline_daemon(config, state_dir: Path) -> Daemon:
    shell = config.shell.with_state_dir(state_dir)
    d = Daemon(config, shell, Options(replay="test"))
    d.build()
    d.outbox = Outbox(Path(state_dir) / "outbox.sqlite", shell.outbox)
    return d
