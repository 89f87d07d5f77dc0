"""The daemon on a vehicle with only bogie A instrumented: ``run --replay`` of bogie A's frames with
a config declaring bogie B ``instrumented: false`` publishes bogie A's estimates only, raises no
sensor alarm for bogie B and says in its health which bogies it monitors."""

from __future__ import annotations

import subprocess

import numpy as np

from locomon_edge.frames import read_frames, write_frames

from .conftest import config_copy, daemon_cmd, daemon_env, free_port, synthetic_recording


def test_replay_one_bogie_vehicle(tmp_path, collector):
    both = synthetic_recording(tmp_path / "both.blf", 4.0)
    frames = read_frames(both)
    rec = tmp_path / "bogie_a.blf"
    write_frames(rec, frames.take(np.nonzero(frames.channel == 0)[0]))

    def one_bogie(data):
        data["vehicle"]["bogies"]["B"] = {"instrumented": False}

    cfg = config_copy(tmp_path, one_bogie)
    cmd = daemon_cmd("--config", str(cfg), "--replay", str(rec), "--speed", "max", "--state-dir", str(tmp_path / "state"),
                     "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--zenoh-connect", collector.endpoint)
    proc = subprocess.run(cmd, env=daemon_env(), capture_output=True, timeout=180)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    assert collector.wait_for(lambda c: any(k.endswith("/health") for k, _ in c.samples), 10)
    got = collector.by_key()
    health = [b for k, bodies in got.items() if k.endswith("/health") for b in bodies]
    assert health[-1]["bogies"] == {"monitored": {"A": "recommended"}, "not_instrumented": ["B"]}
    assert set(health[-1]["assembler"]["bogies"]) == {"A"}
    assert not [ch for h in health for ch in (h["sensors"] or {}).get("faults", {}) if ch.startswith("B.")]
    estimates = [k for k in got if "/estimates/" in k]
    assert estimates and all("/estimates/A/" in k for k in estimates), sorted(got)
    alarms = [b for k, bodies in got.items() if "/alarms" in k for b in bodies]
    assert not [a for a in alarms if "B" == (a.get("alarm") or {}).get("bogie")]
