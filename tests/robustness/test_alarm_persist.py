"""An alarm event is on disk in the outbox before it is published on Zenoh (issue 8, item 6): a
power cut between the two must not leave the depot with an event the restarted daemon has lost."""

from __future__ import annotations

import json
import sqlite3
import time

from locomon_edge.shell import runtime

from ._daemon import offline_daemon


class _RecordingLink:
    """Stands in for the Zenoh link: at each put, reads the outbox file from another connection."""

    def __init__(self, db_path):
        self.db_path = db_path
        self.seen: list[tuple[int, bool]] = []

    def put(self, suffix, obj, payload=None):
        if suffix == "alarms/events":
            con = sqlite3.connect(self.db_path, timeout=5)
            try:
                rows = [json.loads(p)["seq"] for (p,) in con.execute("SELECT payload FROM records WHERE kind='alarm'")]
            finally:
                con.close()
            self.seen.append((obj["seq"], obj["seq"] in rows))
        return True

    def matched(self, suffix):
        return True


def _event(i):
    return {"sequence": i, "event": "updated", "alarm": {"id": f"loco-0001-{i:06d}", "state": "raised"}}


def test_alarm_events_are_durable_before_they_are_published(config, tmp_path):
    d = offline_daemon(config, tmp_path)
    link = d.link = _RecordingLink(tmp_path / "outbox.sqlite")
    try:
        # snapshots queued ahead of the events must not matter either
        for k in range(50):
            d.outbox.append("snapshot", "estimates", {"k": k, "pad": "x" * 2000}, k)
        for i in range(1, 6):
            d._publish_event(_event(i))
    finally:
        d.outbox.close()
    assert len(link.seen) == 5
    assert all(on_disk for _, on_disk in link.seen), link.seen


def test_a_stuck_outbox_delays_an_alarm_event_only_boundedly(config, tmp_path, monkeypatch):
    d = offline_daemon(config, tmp_path)
    link = d.link = _RecordingLink(tmp_path / "outbox.sqlite")
    monkeypatch.setattr(runtime, "ALARM_PERSIST_TIMEOUT_S", 0.2)
    monkeypatch.setattr(d.outbox, "flush", lambda timeout=10.0: (time.sleep(timeout), False)[1])
    try:
        t0 = time.monotonic()
        d._publish_event(_event(1))
        waited = time.monotonic() - t0
    finally:
        monkeypatch.undo()
        d.outbox.close()
    assert len(link.seen) == 1  # published anyway: the cab is never held back by a slow disk
    assert 0.15 < waited < 2.0
