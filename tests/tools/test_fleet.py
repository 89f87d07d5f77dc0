"""Fleet scale, reduced: simulated vehicles -> one router -> one collector; live burst, then all back
at once from a stretch out of reach; every outbox record stored exactly once (tools/fleet_sim.py)."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.support.processes import PY, TOOLS, query


@pytest.mark.slow
def test_fleet_burst_and_simultaneous_catch_up(tmp_path):
    n_veh, burst, hours, day_alarms = 6, 30, 2.0, 12
    db, out = tmp_path / "depot.sqlite", tmp_path / "fleet.json"
    r = subprocess.run([PY, str(TOOLS / "fleet_sim.py"), "--vehicles", str(n_veh), "--burst", str(burst),
                        "--live-s", "6", "--hours", str(hours), "--day-alarms", str(day_alarms),
                        "--db", str(db), "--out", str(out), "--timeout-s", "120"],
                       capture_output=True, text=True, timeout=400)
    res = json.loads(out.read_text())
    assert r.returncode == 0 and res["ok"], (res, r.stderr[-3000:])
    n_snap = int(hours * 3600 / res["snapshot_interval_s"])
    per_vehicle = burst + n_snap + day_alarms
    # independently of the tool's own check: the database holds seq 1..N of every vehicle once
    rows = query(db, "SELECT vehicle, COUNT(*), MIN(seq), MAX(seq), COUNT(DISTINCT seq) FROM records GROUP BY vehicle")
    assert len(rows) == n_veh
    for vehicle, n, lo, hi, distinct in rows:
        assert (n, lo, hi, distinct) == (per_vehicle, 1, per_vehicle, per_vehicle), vehicle
    ev = query(db, "SELECT COUNT(*), COUNT(DISTINCT vehicle || '/' || seq) FROM alarm_events")[0]
    assert ev == (n_veh * (burst + day_alarms),) * 2
    assert query(db, "SELECT COUNT(*) FROM alarm_events WHERE via='outbox'")[0][0] >= n_veh * day_alarms
    snap_rows = query(db, "SELECT COUNT(*) FROM estimates WHERE source='snapshot'")[0][0]
    assert snap_rows == n_veh * n_snap * res["estimates_per_vehicle"]
    assert res["all_acked"] and res["catchup_s"] is not None and res["burst_stored_s"] is not None
    assert res["raw_windows"] == n_veh * (burst + day_alarms)


@pytest.mark.slow
def test_router_mesh_restart_loses_nothing(tmp_path):
    """Two routers: the vehicles (two emulator processes) on router 0, the collector on router 1, so
    live samples, the collector's outbox queries and its acknowledgements all cross the router link.
    Router 0 is SIGKILLed after the burst; the vehicles raise alarms while it is down (their live
    puts go nowhere) and it is started again on the same port: the collector catches every outbox up
    and the database holds every record of every vehicle exactly once."""
    n_veh, burst, outage_alarms, hours, day_alarms = 4, 5, 3, 1.0, 4
    db, out = tmp_path / "depot.sqlite", tmp_path / "fleet.json"
    r = subprocess.run([PY, str(TOOLS / "fleet_sim.py"), "--vehicles", str(n_veh), "--vehicle-procs", "2",
                        "--routers", "2", "--live-s", "6", "--burst", str(burst), "--router-outage-s", "6",
                        "--outage-alarms", str(outage_alarms), "--hours", str(hours), "--day-alarms", str(day_alarms),
                        "--db", str(db), "--out", str(out), "--phase-timeout-s", "90", "--raw-wait-s", "60"],
                       capture_output=True, text=True, timeout=400)
    res = json.loads(out.read_text())
    assert r.returncode == 0 and res["ok"], (res, r.stderr[-3000:])
    assert (res["routers"], res["vehicle_routers"], res["collector_router"]) == (2, [0], 1)
    outage = res["phases"]["router_outage"]
    assert outage["vehicles_on_it"] == n_veh and outage["alarms_raised_while_down"] == n_veh * outage_alarms
    assert outage["vehicles_linked_after"] == n_veh
    n_snap = int(hours * 3600 / res["snapshot_interval_s"])
    n_alarms = burst + outage_alarms + day_alarms
    per_vehicle = n_alarms + n_snap
    rows = query(db, "SELECT vehicle, COUNT(*), MIN(seq), MAX(seq), COUNT(DISTINCT seq) FROM records GROUP BY vehicle")
    assert len(rows) == n_veh
    for vehicle, n, lo, hi, distinct in rows:
        assert (n, lo, hi, distinct) == (per_vehicle, 1, per_vehicle, per_vehicle), vehicle
    ev = query(db, "SELECT COUNT(*), COUNT(DISTINCT vehicle || '/' || seq) FROM alarm_events")[0]
    assert ev == (n_veh * n_alarms,) * 2
    via = dict(query(db, "SELECT via, COUNT(*) FROM alarm_events GROUP BY via"))
    # live alarms crossed the mesh; those raised with the router down can only have come from the outbox
    assert via.get("live", 0) >= n_veh * burst // 2 and via.get("outbox", 0) >= n_veh * (outage_alarms + day_alarms)
    assert res["all_acked"]  # the acknowledgements crossed it back
    assert res["raw_windows"] == n_veh * n_alarms  # raw-window queries too


def _postgresql_or_skip():
    """A throwaway PostgreSQL server (tools/pgtemp.py), or a skip (a failure with
    LOCOMON_REQUIRE_POSTGRESQL=1, as in CI) when the distribution's binaries or psycopg are missing."""
    import os

    from pgtemp import TempPostgres, find_binaries

    missing = None
    if find_binaries() is None:
        missing = "PostgreSQL binaries not found (/usr/lib/postgresql/*/bin/initdb): apt-get install postgresql"
    else:
        try:
            import psycopg  # noqa: F401
        except ImportError:
            missing = "psycopg not installed: pip install -e '.[dev]'"
    if missing:
        if os.environ.get("LOCOMON_REQUIRE_POSTGRESQL") == "1":
            pytest.fail(missing + " (LOCOMON_REQUIRE_POSTGRESQL=1)")
        pytest.skip(missing)
    return TempPostgres()


@pytest.mark.slow
def test_two_collectors_one_killed_and_a_router_restart_postgresql(tmp_path):
    """The done-when run, small: vehicles multiplexed on one Zenoh session per emulator process,
    two routers (router 0 SIGKILLed and restarted), two collectors on one PostgreSQL database, the
    one holding most vehicle leases SIGKILLed and started again under a new id: its leases go to
    the other collector, and the database holds every record of every vehicle exactly once."""
    n_veh, burst, outage_alarms, hours, day_alarms = 6, 4, 2, 1.0, 3
    out = tmp_path / "fleet.json"
    with _postgresql_or_skip() as pg:
        url = pg.new_database("fleet_test")
        r = subprocess.run([PY, str(TOOLS / "fleet_sim.py"), "--vehicles", str(n_veh), "--vehicle-procs", "2",
                            "--routers", "2", "--db", url, "--collectors", "2", "--lease-s", "6",
                            "--collector-kill-s", "4", "--router-outage-s", "4", "--live-s", "6", "--burst", str(burst),
                            "--outage-alarms", str(outage_alarms), "--hours", str(hours), "--day-alarms",
                            str(day_alarms), "--out", str(out), "--phase-timeout-s", "90", "--raw-wait-s", "60"],
                           capture_output=True, text=True, timeout=400)
        res = json.loads(out.read_text())
        assert r.returncode == 0 and res["ok"], (res, r.stderr[-3000:])
        assert res["sessions"] == "process" and res["collectors"] == 2
        co = res["phases"]["collector_outage"]
        assert co["leases_held_at_kill"] >= n_veh // 2 and co["handover_s"] is not None
        # after the hand-over every lease was held by the survivor or the restarted collector, none by
        # the killed one's id (the table is empty now: a clean stop releases its leases)
        assert sum(co["leases_after"].values()) == n_veh and co["collector_id"] not in co["leases_after"]
        assert query(url, "SELECT COUNT(*) FROM vehicle_leases")[0][0] == 0
        n_snap = int(hours * 3600 / res["snapshot_interval_s"])
        n_alarms = burst + 2 * outage_alarms + day_alarms  # router outage and collector outage each raise some
        per_vehicle = n_alarms + n_snap
        rows = query(url, "SELECT vehicle, COUNT(*), MIN(seq), MAX(seq), COUNT(DISTINCT seq) FROM records "
                          "GROUP BY vehicle")
        assert len(rows) == n_veh
        for vehicle, n, lo, hi, distinct in rows:
            assert (n, lo, hi, distinct) == (per_vehicle, 1, per_vehicle, per_vehicle), vehicle
        assert query(url, "SELECT COUNT(*), COUNT(DISTINCT vehicle || '/' || seq) FROM alarm_events")[0] == (
            (n_veh * n_alarms,) * 2)
        # the collectors split the live stream: each left some vehicles' estimates to the lease holder
        assert sum(res[c].get("live_left_to_lease_holder", 0) for c in ("collector-0", "collector-1")) > 0
