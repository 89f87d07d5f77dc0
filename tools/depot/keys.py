"""The wire protocol's names, from :mod:`locomon_edge.protocol` (the one definition)."""

from locomon_edge.protocol import *  # noqa: F401,F403
from locomon_edge.protocol import PAYLOAD_SCHEMA  # noqa: F401
