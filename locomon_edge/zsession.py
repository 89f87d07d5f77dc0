"""Zenoh session configs and open/wait helpers of the daemon, the cab display, the depot
collector and router, the fleet simulator and the tests.

Every session: multicast scouting and gossip off, explicit endpoints only.

- :func:`zenoh_config`: the daemon's session, from its JSON5 file (``config/zenoh-vehicle.json5``);
  ``listen`` / ``connect`` replace the file's endpoints.
- :func:`loopback_config`: a peer with explicit endpoints only, for tests and tools.
- :func:`session_config` / :func:`open_session`: the cab's and the depot's sessions. ``mode`` is
  ``peer`` (connect to the vehicle's or the depot router's endpoint), ``router`` (the depot's own
  router, started from the Python package: no zenohd) or ``client``. ``config_file`` (a JSON5 file
  such as ``config/zenoh-client.json5``) is read first; ``listen`` / ``connect`` replace its
  endpoints. These sessions keep retrying a lost or not yet started endpoint.

zenoh is imported inside the functions, so importing this module stays cheap.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path


def zenoh_config(config_file: str | Path, listen: list[str] | None = None, connect: list[str] | None = None):
    import zenoh

    conf = zenoh.Config.from_file(str(config_file))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def loopback_config(listen: list[str] | None = None, connect: list[str] | None = None):
    """A session config for tests and tools: peer, no multicast scouting, no gossip, explicit endpoints."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    return conf


def session_config(mode: str = "peer", listen: list[str] | None = None, connect: list[str] | None = None,
                   config_file: str | Path | None = None):
    import zenoh

    if mode not in ("peer", "router", "client"):
        raise ValueError(f"zenoh mode must be peer, router or client (got {mode!r})")
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if listen is not None or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    if connect is not None or not config_file:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    # keep retrying a lost or not-yet-started endpoint (vehicle out of reach, router restarting)
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/retry", '{"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2}')
    return conf


def open_session(mode: str = "peer", listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | Path | None = None):
    import zenoh

    return zenoh.open(session_config(mode, listen, connect, config_file))


def n_transports(session) -> int:
    try:
        return len(session.info.transports())
    except Exception:  # noqa: BLE001 - closed session
        return 0


def wait_transport(session, timeout_s: float = 10.0) -> bool:
    """Wait until the session has at least one open transport (routes are exchanged right after)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if n_transports(session):
            return True
        time.sleep(0.05)
    return False


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (the OS's pick)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcp(port: int) -> str:
    """The loopback endpoint ``tcp/127.0.0.1:PORT``."""
    return f"tcp/127.0.0.1:{int(port)}"
