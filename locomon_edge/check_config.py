"""``locomon-edge check-config CONFIG``: validate the config and its DBC, print a summary."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=None, help="config YAML (default: the bundled config/locomon.yaml)")


def main(args: argparse.Namespace) -> int:
    from .config import load_config
    from .frames.dbc import load_codec

    cfg = load_config(args.config)
    codec = load_codec(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)
    v = cfg.vehicle
    print(f"{cfg.path}: OK (config hash {cfg.config_hash})")
    print(f"  vehicle {v.id}: {v.total_mass_kg / 1000:.1f} t, {len(v.elements)} elements, layout {v.layout!r}")
    for bg in v.bogies:
        lay = codec.layouts[bg.name]
        fitted = sum(c.fitted for c in v.frame_channels(bg.name))
        print(f"  bogie {bg.name} on {bg.bus}: {lay.name} id {lay.frame_id:#x}, {fitted}/{lay.n_channels} channels fitted")
    return 0
