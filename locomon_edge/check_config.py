"""``locomon-edge check-config CONFIG [--offline]``: validate the config and the files it names, print
a summary saying which files only ``run`` needs (the DBC and the Zenoh session config: ``analyze``
decodes a recording with the frame layout generated from the config when the DBC is absent)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=None, help="config YAML (default: the bundled config/locomon.yaml)")
    p.add_argument("--offline", action="store_true",
                   help="check only what offline analysis needs: the files only `run` needs may be absent")


def main(args: argparse.Namespace) -> int:
    from .config import files_for_run, load_config, missing_for_run
    from .errors import ConfigError
    from .frames.dbc import DEFAULT_FRAME_IDS, codec_for

    cfg = load_config(args.config)
    missing = missing_for_run(cfg)
    if missing and not getattr(args, "offline", False):
        raise ConfigError([*missing[:-1], missing[-1] + " (check-config --offline checks only what `analyze` needs)"],
                          str(cfg.path))
    codec, from_dbc = codec_for(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)  # a broken DBC is an error
    v = cfg.vehicle
    print(f"{cfg.path}: OK (config hash {cfg.config_hash})")
    mass = f"{v.total_mass_kg / 1000:.1f} t" if not v.uninstrumented else f"{v.total_mass_kg / 1000:.1f} t modelled"
    print(f"  vehicle {v.id}: {mass}, {len(v.elements)} elements, layout {v.layout!r}")
    for bg in v.bogies:
        lay = codec.layouts[bg.name]
        fitted = sum(c.fitted for c in v.frame_channels(bg.name))
        print(f"  bogie {bg.name} on {bg.bus}: {lay.name} id {lay.frame_id:#x}, layout {bg.layout!r}, "
              f"{fitted}/{lay.n_channels} channels fitted")
    for name in v.uninstrumented:
        print(f"  bogie {name}: not instrumented (no bus, no frames, no estimates)")
    print("  files only `run` needs (`analyze` works without them):")
    for key, path, why in files_for_run(cfg):
        state = "not given" if path is None else ("present" if path.is_file() else "NOT FOUND")
        print(f"    {key}: {path if path is not None else '-'} ({state}): {why}")
    if not from_dbc:
        ids = ", ".join(f"{b} {i:#x}" for b, i in DEFAULT_FRAME_IDS.items())
        print(f"  without the DBC, recordings are decoded with the frame layout generated from the config "
              f"(ids {ids}, as tools/make_dbc.py writes it)")
    return 0
