"""The frame -> estimate chain shared by the daemon, ``analyze`` and the tools: tick assembler,
block grid, cuts at the diagnosis instants, core, sensor monitor and diagnosis
(:class:`FramePipeline`, :class:`Processing`), and the alarm raw-window ring (:class:`RawRing`).
Pure: no event loop, no files, no clock; :mod:`.build` makes the parts from a config."""

from .driver import FramePipeline, expected_bogie
from .processing import Processing
from .raw_ring import RawRing

__all__ = ["FramePipeline", "Processing", "RawRing", "expected_bogie"]
