"""The operator's log: a ``--speed max`` replay of the paper fault case logs every alarm it raises
(id, severity, components: the outbox's own records), the fresh start and why, health lines and
the exit summary; a restart logs the restored checkpoint, the link of a depot session that
connects, and the close that session sends (``locomon-edge depot close``)."""

from __future__ import annotations

import json
import re
import signal
import sqlite3
import subprocess
import sys
import time

import pytest


from .conftest import daemon_cmd, daemon_env, free_port, start_daemon, synthetic_recording

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fault_log(simulated):
    return simulated("paper-fault-case", 20) / "recording.blf"


def _raised(outbox) -> list[dict]:
    con = sqlite3.connect(outbox)
    try:
        rows = con.execute("SELECT payload FROM records WHERE kind='alarm' ORDER BY seq").fetchall()
    finally:
        con.close()
    events = [json.loads(p)["event"] for (p,) in rows]
    return [e["alarm"] for e in events if e["event"] == "raised"]


def _wait_log(path, pattern: str, proc, timeout_s: float = 300) -> re.Match:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = re.search(pattern, path.read_text(errors="replace"))
        if m:
            return m
        assert proc.poll() is None, f"daemon exited (rc {proc.returncode}) before logging {pattern!r}:\n" \
                                    + path.read_text()[-3000:]
        time.sleep(0.1)
    raise AssertionError(f"no {pattern!r} in the daemon's log:\n" + path.read_text()[-3000:])


def test_alarms_checkpoint_links_close_and_health_are_logged(tmp_path, fault_log):
    state = tmp_path / "state"
    run1 = subprocess.run(daemon_cmd("--replay", str(fault_log), "--speed", "max", "--state-dir", str(state),
                                     "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--health-log-s", "5"),
                          env=daemon_env(), capture_output=True, text=True, timeout=900)
    log1 = run1.stderr
    assert run1.returncode == 0 and "Traceback" not in log1, log1[-3000:]
    assert f"starting fresh: no checkpoint in {state}" in log1
    raised = _raised(state / "outbox.sqlite")
    assert len(raised) >= 3 and any(a["severity"] == "critical" for a in raised), raised
    lines = [ln for ln in log1.splitlines() if "alarm raised: " in ln]
    assert len(lines) == len(raised), lines
    for a in raised:  # one line per alarm, with what the outbox says of it
        line = next(ln for ln in lines if f"alarm raised: {a['id']} " in ln)
        assert f"severity={a['severity']} " in line and f"components={','.join(a['components'])} " in line, line
        assert f"bogie={a['bogie']} " in line and f"condition={a['condition']} " in line, line
    assert re.search(r"INFO \S+: health: sample \d+, \d+ frames in 5 s of recording", log1), log1[-3000:]
    assert "health at exit: " in log1 and f"alarm events since start: {len(raised)} raised" in log1

    # a restart on another recording restores the checkpoint; the depot closes the critical alarm
    critical = next(a for a in raised if a["severity"] == "critical")
    other = synthetic_recording(tmp_path / "other.blf", 40.0)
    port = free_port()
    log2 = tmp_path / "run2.log"
    run2 = start_daemon(["--replay", str(other), "--speed", "1", "--state-dir", str(state),
                         "--zenoh-listen", f"tcp/127.0.0.1:{port}"], log_path=log2)
    try:
        _wait_log(log2, r"restored checkpoint of sample \d+", run2)
        _wait_log(log2, r"INFO \S+: ready in ", run2)
        close = subprocess.run([sys.executable, "-m", "locomon_edge.cli", "depot", "close", critical["id"],
                                "--action", "yaw damper replaced", "--db", str(tmp_path / "depot.sqlite"),
                                "--connect", f"tcp/127.0.0.1:{port}", "--timeout-s", "60"],
                               capture_output=True, text=True, timeout=120)
        assert close.returncode == 0 and json.loads(close.stdout)["sent_now"] is True, close.stderr[-2000:]
        m = _wait_log(log2, rf"alarm closed: {critical['id']} [^\n]*", run2, timeout_s=60)
        assert "severity=critical" in m.group(0) and "action=replaced" in m.group(0), m.group(0)
        assert f"components={','.join(critical['components'])} " in m.group(0), m.group(0)
        _wait_log(log2, r"zenoh link up: client [0-9a-f]+ at tcp/", run2)
        _wait_log(log2, r"zenoh link down: client [0-9a-f]+", run2, timeout_s=60)
        run2.send_signal(signal.SIGTERM)
        assert run2.wait(timeout=60) == 0
    finally:
        if run2.poll() is None:
            run2.kill()
            run2.wait(10)
    text = log2.read_text()
    assert "Traceback" not in text and "health at exit: " in text, text[-3000:]


def test_each_alarm_event_is_one_line_and_a_rise_in_severity_is_an_escalation(tmp_path, caplog):
    """In process, the events the diagnosis, the cab and the depot cause, as the daemon publishes
    them: raised, escalated (with the severity before), updated, acknowledged, closed (with the
    action), cleared; and the summary of the run."""
    import logging

    from locomon_edge.config import load_config
    from tests.robustness._daemon import offline_daemon

    d = offline_daemon(load_config(), tmp_path)

    def ev(event, severity, **extra):
        alarm = {"id": "loco-0001-000007", "severity": severity, "kind": "suspension", "bogie": "B",
                 "components": ["B.yaw_damper.L", "B.yaw_damper.R"], "condition": "failed",
                 "last_seen": {"sample_index": 4242}, **extra}
        return {"sequence": 1, "event": event, "alarm": alarm}

    try:
        with caplog.at_level(logging.INFO, logger="locomon_edge.daemon"):
            for body in (ev("raised", "maintenance"), ev("updated", "critical"), ev("updated", "critical"),
                         ev("acknowledged", "critical"),
                         ev("closed", "critical", closed={"action": "replaced", "note": "new damper"}),
                         ev("cleared", "advisory")):
                d._log_alarm_event(body)
            d.log_health(final=True)
    finally:
        d.outbox.close()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("alarm ")]
    common = "kind=suspension bogie=B components=B.yaw_damper.L,B.yaw_damper.R condition=failed sample=4242"
    assert lines == [
        f"alarm raised: loco-0001-000007 severity=maintenance {common}",
        f"alarm escalated: loco-0001-000007 severity=critical (was maintenance) {common}",
        f"alarm updated: loco-0001-000007 severity=critical {common}",
        f"alarm acknowledged: loco-0001-000007 severity=critical {common}",
        f"alarm closed: loco-0001-000007 severity=critical action=replaced note='new damper' {common}",
        f"alarm cleared: loco-0001-000007 severity=advisory {common}",
    ]
    assert d._alarm_counts == {"raised": 1, "escalated": 1, "updated": 1, "acknowledged": 1, "closed": 1,
                               "cleared": 1}
    assert any(r.getMessage().startswith("health at exit: ") for r in caplog.records)


def test_an_unreachable_depot_is_a_warning_not_silence(tmp_path, caplog):
    """Connect endpoints that no router or peer answers on: one warning naming them (once per
    outage), where before the daemon ran to the end without a word."""
    import asyncio
    import logging

    from locomon_edge.config import load_config
    from locomon_edge.shell.zenoh_link import ZenohLink, loopback_config
    from tests.robustness._daemon import offline_daemon

    d = offline_daemon(load_config(), tmp_path)
    nobody = f"tcp/127.0.0.1:{free_port()}"

    async def scenario():
        with ZenohLink(loopback_config(connect=[nobody]), "locomon/loco-0001", asyncio.get_running_loop()) as link:
            d.link = link
            d.opts.link_warn_s = 0.0
            d._check_link()
            await asyncio.sleep(0.05)
            d._check_link()
            d._check_link()
            d.link = None

    try:
        with caplog.at_level(logging.INFO, logger="locomon_edge.daemon"):
            asyncio.run(scenario())
    finally:
        d.outbox.close()
    warned = [r.getMessage() for r in caplog.records if "no router or peer reached" in r.getMessage()]
    assert len(warned) == 1 and nobody in warned[0] and "outbox" in warned[0], warned
