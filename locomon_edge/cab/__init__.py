"""The cab display (``locomon-edge cab``): active alarms with advice, every bogie's components,
link and daemon health, and the driver's acknowledgement.

:mod:`.model` is the screen's state fed with the daemon's messages, :mod:`.screen` draws it
(rich, the ``[ground]`` extra) and :mod:`.cli` is the command with its Zenoh subscriber. Imports
only the protocol, the config and the Zenoh session helpers, never the daemon.
"""
