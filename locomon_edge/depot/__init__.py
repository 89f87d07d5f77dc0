"""The depot (``locomon-edge depot ...``): :mod:`.collector` subscribes to every vehicle and
catches up their outboxes, :mod:`.store` keeps everything once in SQLite, :mod:`.report` draws
one vehicle's HTML report, :mod:`.cli` is the command. Imports only the protocol, the config and
the Zenoh session helpers, never the daemon.
"""
