"""``locomon-edge run``: the on-board daemon (one asyncio process).

    locomon-edge run --config CONFIG [--replay LOG [--speed X|max]]
                     [--zenoh-listen EP] [--zenoh-connect EP] [--state-dir DIR] [--bus A=can0]

Frames (SocketCAN readers on the loop, or a replayed log through the same handler) -> tick
assembler -> core (+ sensor monitor, diagnosis on sample time) -> Zenoh (estimates at
``daemon.publish_interval_ms``, alarm events on change, health heartbeat), outbox (alarm events,
snapshots every ``outbox.snapshot_interval_s``, raw windows with each raised alarm), checkpoint
(periodic and at exit). sd_notify READY=1 once every numba kernel is compiled or loaded from the
cache, WATCHDOG=1 from a loop task. SIGTERM/SIGINT: clean shutdown (last estimates and health,
checkpoint, outbox flushed, everything undeclared). Key expressions and payloads: README.

Before anything is compiled or opened, the command checks what the operator gave it: the Zenoh
endpoints (syntax, and that no one listens on a listen port yet), the recording, and the state
directory, which it creates and locks (:class:`~locomon_edge.shell.state_dir.StateDirLock`: one
daemon per state directory). Each problem is one line and exit status 1.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="config YAML (default: the bundled config/locomon.yaml)")
    p.add_argument("--replay", metavar="LOG", help="read a recorded .blf/.asc/.log instead of SocketCAN; exit at its end")
    p.add_argument("--speed", default="1", help="replay speed factor, or 'max' (default 1 = real time)")
    p.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", help="replace the JSON5 file's listen endpoints")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", help="replace its connect endpoints")
    p.add_argument("--state-dir", help="checkpoint/outbox directory (default: daemon.state_dir)")
    p.add_argument("--bus", action="append", default=[], metavar="BOGIE=IFACE", help="override a bogie's bus (A=vcan0)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    p.add_argument("--layout", metavar="NAME", default=None,
                   help="sensor layout, a name under the config's sensors.layouts (default: its sensors.layout)")
    p.add_argument("--health-log-s", type=float, default=300.0, metavar="S",
                   help="log a health line (frames, drops, CPU, latency) every S seconds; in a replay, "
                        "seconds of the recording (default 300; 0 = only at exit)")


def main(args) -> int:
    import asyncio
    import logging

    from .process import keep_scipy_out

    keep_scipy_out()  # before numba is imported (shell/process.py)

    from .. import _numba_cache

    stale = _numba_cache.prune_stale()  # kernels of code versions no longer installed

    from ..config import load_config
    from ..errors import InputError

    cfg = load_config(args.config, {"sensors.layout": args.layout} if getattr(args, "layout", None) else None)
    from ..config import missing_for_run
    from ..errors import ConfigError

    missing = missing_for_run(cfg)  # optional offline, needed here
    if missing:
        raise ConfigError(missing, str(cfg.path))
    speed: float | None
    if str(args.speed).lower() == "max":
        speed = None
    else:
        try:
            speed = float(args.speed)
        except ValueError as e:
            raise InputError(f"--speed must be a number or 'max' (got {args.speed!r})") from e
        if not speed > 0:
            raise InputError(f"--speed must be > 0 (got {args.speed!r})")
    buses = {}
    for item in args.bus:
        bogie, _, iface = item.partition("=")
        if bogie in cfg.vehicle.uninstrumented:
            raise InputError(f"--bus {item}: bogie {bogie} is not instrumented in {cfg.path} (no frames, no bus)")
        if bogie not in [b.name for b in cfg.vehicle.bogies] or not iface:
            raise InputError(f"--bus must be BOGIE=IFACE with a bogie of the vehicle (got {item!r})")
        buses[bogie] = iface
    if args.health_log_s is None or not args.health_log_s >= 0:
        raise InputError(f"--health-log-s must be >= 0 seconds (got {args.health_log_s!r})")
    shell = cfg.shell
    if args.state_dir:
        shell = shell.with_state_dir(args.state_dir)
    from pathlib import Path

    from .. import zsession

    zsession.check_endpoints(args.zenoh_listen, "--zenoh-listen", listening=True)
    zsession.check_endpoints(args.zenoh_connect, "--zenoh-connect")
    conf = zsession.zenoh_config(shell.zenoh.config_file, args.zenoh_listen, args.zenoh_connect)
    if args.replay and not Path(args.replay).is_file():
        raise InputError(f"--replay {args.replay}: recording not found")
    if args.replay and not getattr(args, "layout", None) and Path(args.replay).suffix.lower() in (".blf", ".asc", ".log"):
        from ..layouts import recording_layout_mismatch

        problem = recording_layout_mismatch(cfg, args.replay)
        if problem:
            raise InputError(problem)
    from .runtime import Daemon, Options
    from .state_dir import StateDirLock

    opts = Options(
        replay=args.replay,
        speed=speed,
        listen=args.zenoh_listen,
        connect=args.zenoh_connect,
        buses=buses,
        fresh=args.fresh,
        health_log_s=float(args.health_log_s),
    )
    log = logging.getLogger(__name__)
    log.debug("options %s", opts)
    if stale:
        log.info("removed the numba caches of other code versions: %s", ", ".join(p.name for p in stale))
    with StateDirLock(shell.daemon.state_dir):  # first: a second daemon is told whose the directory is
        zsession.check_listen_free(zsession.config_endpoints(conf, "listen"), "--zenoh-listen")
        return asyncio.run(Daemon(cfg, shell, opts).run())
