"""A batch of raw CAN frames as numpy arrays: what every frame source hands to the tick assembler.

The recording readers (:mod:`locomon_edge.frames.recordings`, :mod:`locomon_edge.frames.blf`) and
the live SocketCAN reader (:mod:`locomon_edge.shell.sources`) all produce a :class:`FrameBatch`, so
everything after them is one path. Fields, one row per frame in arrival order::

    batch.timestamp       # float64 (n,)  s, as recorded (BLF/candump: UNIX time)
    batch.channel         # int16 (n,)    bus number: 0 = can0 (bogie A), 1 = can1 (bogie B); -1 unknown
    batch.arbitration_id  # uint32 (n,)
    batch.is_fd           # bool (n,)
    batch.dlc             # uint8 (n,)    data length in *bytes* (0..64), not the DLC code
    batch.data            # uint8 (n, 64) payload, zero padded
    batch.flags           # uint8 (n,)    FLAG_ERROR | FLAG_REMOTE | FLAG_EXTENDED

Error and remote frames are kept and flagged, so the assembler can count them.

Bus numbers: python-can reports BLF/ASC channels as 0-based integers (BLF channel 1 -> 0);
candump logs and SocketCAN name the interface (``can1``, ``vcan0``): the trailing digits give the
number (:func:`bus_number`).

Pure: numpy only, no file access.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

FRAME_DATA_BYTES = 64
FLAG_ERROR = 0x01
FLAG_REMOTE = 0x02
FLAG_EXTENDED = 0x04
_TRAILING_DIGITS = re.compile(r"(\d+)$")


@dataclass
class FrameBatch:
    """A batch of raw CAN frames in arrival order (see the module docstring for the fields)."""

    timestamp: np.ndarray
    channel: np.ndarray
    arbitration_id: np.ndarray
    is_fd: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    flags: np.ndarray

    def __len__(self) -> int:
        return int(self.timestamp.shape[0])

    @classmethod
    def empty(cls) -> "FrameBatch":
        return cls(
            np.zeros(0, np.float64),
            np.zeros(0, np.int16),
            np.zeros(0, np.uint32),
            np.zeros(0, bool),
            np.zeros(0, np.uint8),
            np.zeros((0, FRAME_DATA_BYTES), np.uint8),
            np.zeros(0, np.uint8),
        )

    def take(self, index) -> "FrameBatch":
        """A sub-batch (boolean mask, slice or index array)."""
        return FrameBatch(
            self.timestamp[index],
            self.channel[index],
            self.arbitration_id[index],
            self.is_fd[index],
            self.dlc[index],
            self.data[index],
            self.flags[index],
        )

    @staticmethod
    def concat(batches: list["FrameBatch"]) -> "FrameBatch":
        if not batches:
            return FrameBatch.empty()
        return FrameBatch(*(np.concatenate([getattr(b, f) for b in batches]) for f in _FIELDS))


_FIELDS = ("timestamp", "channel", "arbitration_id", "is_fd", "dlc", "data", "flags")


def bus_number(channel) -> int:
    """0-based bus number of a python-can channel (int, ``'can1'``, ``'vcan0'``, ``'1'``); -1 if none."""
    if channel is None:
        return -1
    if isinstance(channel, (int, np.integer)):
        return int(channel)
    m = _TRAILING_DIGITS.search(str(channel))
    return int(m.group(1)) if m else -1
