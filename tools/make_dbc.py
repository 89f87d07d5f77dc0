"""Generate config/locomon_sensors.dbc from the vehicle and sensor definitions in the config.

    python tools/make_dbc.py [--config config/locomon.yaml] [--out config/locomon_sensors.dbc]

The DBC carries every sensor slot defined in ``sensors.definitions`` (the `recommended`
layout's superset); a layout that does not fit a sensor sends raw -32768 (not available) there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from locomon_edge.vehicle import parse_vehicle  # noqa: E402
from locomon_edge.schema import Problems, Section  # noqa: E402
from locomon_edge.frames import write_dbc  # noqa: E402
from locomon_edge.config import load_yaml  # noqa: E402


def main(config_path: Path, out: Path) -> int:
    data = load_yaml(config_path)
    problems = Problems(str(config_path))
    top = Section(data, "", problems)
    vehicle = parse_vehicle(top.section("vehicle"), top.section("sensors"))
    problems.raise_if_any()
    write_dbc(vehicle, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "locomon.yaml")
    ap.add_argument("--out", type=Path, default=ROOT / "config" / "locomon_sensors.dbc")
    a = ap.parse_args()
    sys.exit(main(a.config, a.out))
