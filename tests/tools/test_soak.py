"""tools/soak.py on a few seconds: the looped stream is continuous, RSS growth and latency drift are
reported over non-overlapping first/last windows, and the RSS limit gates the exit status."""

from __future__ import annotations

import json

import numpy as np
import pytest

import soak


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory):
    return soak.make_recording(tmp_path_factory.mktemp("soak"), seconds=2.0)


def test_looper_continues_counters_across_loops(short_recording):
    from locomon_edge.frames import read_frames

    lo = soak.Looper(read_frames(short_recording), 1000.0)
    n = lo.n_ticks
    b1, k1 = lo.frames(n - 5, 10, 0.0)  # the end of the first loop: only its last 5 ticks
    b2, k2 = lo.frames(n, 10, 0.0)  # the start of the second
    c1 = b1.data[:, 0:2].copy().view("<u2").reshape(-1)
    c2 = b2.data[:, 0:2].copy().view("<u2").reshape(-1)
    assert k1 == 5 and k2 == 10
    assert int(c2.min()) == (int(c1.max()) + 1) % 65536  # the counter goes on, no wrap back
    assert np.all(np.diff(b2.timestamp) >= 0) and b2.timestamp.min() > b1.timestamp.max()


def test_short_soak_reports_growth_and_drift(short_recording, tmp_path, capsys):
    rc = soak.main(["--minutes", "0.1", "--recording", str(short_recording), "--json", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    rep = json.loads((tmp_path / "s.json").read_text())
    assert rc == 0, out
    assert rep["ticks"] == 6000 and rep["lost_ticks"] == 0 and rep["bad_frames"] == 0  # 3 loops of 2 s, seamless
    assert rep["window_s"] == pytest.approx(2.0)  # a third of the run: first and last windows apart
    assert rep["batches"] == 600
    for k in ("rss_growth_mib", "latency_p99_drift_ms", "latency_p50_drift_ms"):
        assert np.isfinite(rep[k]), k
    assert "RSS" in out and "latency drift" in out and "PASS" in out
    # the RSS limit gates the exit status
    rc = soak.main(["--minutes", "0.05", "--recording", str(short_recording), "--max-rss-growth-mib", "-1"])
    assert rc == 1 and "FAIL" in capsys.readouterr().out
