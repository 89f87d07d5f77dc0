"""Live and offline raise the same alarms for the same frames: the daemon replays a simulated
paper-fault-case log (recommended layout), a Zenoh subscriber on loopback collects its alarm
events, and ``analyze`` on the same log reports the same events at the same sample indices."""

from __future__ import annotations

import subprocess

import pytest

from locomon_edge.analyze import analyze
from locomon_edge.config import load_config

from .conftest import daemon_cmd, daemon_env, free_port

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fault_log(simulated):
    return simulated("paper-fault-case", 20) / "recording.blf"


def _key(event: dict) -> tuple:
    a = event["alarm"]
    return (event["event"], a["kind"], a["severity"], tuple(a["components"]), a["first_seen"]["sample_index"],
            a["last_seen"]["sample_index"])


def test_daemon_and_analyze_raise_the_same_alarms(tmp_path, collector, fault_log):
    cmd = daemon_cmd("--replay", str(fault_log), "--speed", "max", "--state-dir", str(tmp_path / "state"),
                     "--fresh", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--zenoh-connect",
                     collector.endpoint)
    proc = subprocess.run(cmd, env=daemon_env(), capture_output=True, timeout=240)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    cfg = load_config()
    key = f"locomon/{cfg.vehicle.id}/alarms/events"
    assert collector.wait_for(lambda c: any(k == key for k, _ in c.samples), 10)
    live = [_key(p["event"]) for p in collector.by_key()[key]]

    report = analyze(fault_log, cfg, progress=False)[0]
    offline = [_key(e) for e in report["alarms"]]

    assert live == offline
    raised = {(sev, comps) for ev, kind, sev, comps, *_ in offline if ev == "raised"}
    assert ("critical", ("A.yaw_damper.L", "A.yaw_damper.R")) in raised
    assert all(kind == "suspension" for _, kind, *_ in offline)


def test_alarm_ids_never_repeat_after_a_restart_without_checkpoint(tmp_path, fault_log):
    """A power cut can lose the checkpoint (or leave an older one) while the outbox keeps the
    alarms raised since: the restarted daemon numbers its alarms on from the outbox, so an id the
    depot may close names one alarm only."""
    import json
    import sqlite3

    state = tmp_path / "state"
    for _ in range(2):  # the second run starts without any checkpoint (--fresh), as after a cut
        cmd = daemon_cmd("--replay", str(fault_log), "--speed", "max", "--state-dir", str(state), "--fresh",
                         "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}")
        proc = subprocess.run(cmd, env=daemon_env(), capture_output=True, timeout=240)
        assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    db = next(state.glob("*.sqlite*"))
    with sqlite3.connect(db) as con:
        events = [json.loads(p)["event"] for (p,) in con.execute("SELECT payload FROM records WHERE kind='alarm' ORDER BY seq")]
    raised = [e["alarm"]["id"] for e in events if e["event"] == "raised"]
    assert len(raised) >= 8  # the paper faults' alarms, raised in both runs
    assert len(set(raised)) == len(raised), raised
    seqs = [e["sequence"] for e in events]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
