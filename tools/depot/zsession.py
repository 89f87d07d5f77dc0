"""Zenoh sessions: see :mod:`locomon_edge.zsession` (the one definition)."""

from locomon_edge.zsession import free_port, n_transports, open_session, session_config, tcp, wait_transport  # noqa: F401
