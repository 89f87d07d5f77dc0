"""daemon_settings: ``daemon.short_gap_ms`` (was the constant SHORT_GAP_S) validated like every key,
and a bad value stops the daemon at start, naming the key and the value."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from locomon_edge.config import DEFAULT_CONFIG, ConfigError, load_config
from locomon_edge.daemon_settings import SHORT_GAP_MS, short_gap_s


def _config_with(tmp_path: Path, line: str | None) -> Path:
    """A copy of config/ with the daemon's ``short_gap_ms:`` line replaced (None: removed)."""
    dst = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG.parent, dst, ignore=shutil.ignore_patterns("scenarios"))
    cfg = dst / "locomon.yaml"
    lines = cfg.read_text().splitlines(keepends=True)
    hits = [i for i, x in enumerate(lines) if x.startswith("  short_gap_ms:")]
    assert len(hits) == 1, "config/locomon.yaml has one daemon.short_gap_ms line"
    if line is None:
        del lines[hits[0]]
    else:
        lines[hits[0]] = f"  short_gap_ms: {line}\n"
    cfg.write_text("".join(lines))
    return cfg


def test_short_gap_is_read_from_the_config_with_a_default(tmp_path):
    cfg = load_config()
    assert cfg.shell.daemon.short_gap_ms == 3.0 and short_gap_s(cfg) == pytest.approx(0.003)
    assert load_config(_config_with(tmp_path / "a", "7.5")).shell.daemon.short_gap_ms == 7.5
    assert load_config(_config_with(tmp_path / "b", None)).shell.daemon.short_gap_ms == SHORT_GAP_MS
    assert short_gap_s(object()) == SHORT_GAP_MS / 1000.0  # a config without shell settings


@pytest.mark.parametrize("value, fragment", [
    ("-1", "-1"),
    ("3 ms", "'3 ms'"),
    (".nan", "nan"),
    ("60", "must not exceed max_bridge_ms (50 ms)"),
])
def test_bad_short_gap_names_the_key_and_the_value(tmp_path, value, fragment):
    with pytest.raises(ConfigError) as e:
        load_config(_config_with(tmp_path, value))
    text = str(e.value)
    assert "daemon.short_gap_ms" in text and fragment in text, text


def test_bad_short_gap_stops_the_daemon_at_start(tmp_path):
    cfg = _config_with(tmp_path, "-2")
    rec = tmp_path / "one_frame.log"
    rec.write_text("(1700000000.000000) can0 110##1" + "00" * 64 + "\n")
    proc = subprocess.run([sys.executable, "-m", "locomon_edge.cli", "--log-level", "WARNING", "run", "--config",
                           str(cfg), "--replay", str(rec), "--state-dir", str(tmp_path / "state")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, (proc.stdout[-1000:], proc.stderr[-2000:])
    assert "daemon.short_gap_ms" in proc.stderr and "-2" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "state").exists()  # stopped before it touched its state


def test_the_core_gates_short_gaps_by_the_config_key(tmp_path):
    from locomon_edge.core import MonitoringCore

    cfg = load_config(_config_with(tmp_path, "7"))
    core = MonitoringCore(cfg)
    assert core.short_gap_ticks == 7
