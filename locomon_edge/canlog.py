"""Recorded CAN logs (.blf, .asc, candump .log) read into numpy frame batches.

This is the one reader of recordings for ``analyze`` and for ``run --replay``; the live
SocketCAN reader produces the same :class:`FrameBatch`, so everything after it is one path.

Stable interface::

    for batch in iter_frame_batches("recording.blf", batch_size=4096):
        batch.timestamp       # float64 (n,)  s, as recorded (BLF/candump: UNIX time)
        batch.channel         # int16 (n,)    bus number: 0 = can0 (bogie A), 1 = can1 (bogie B); -1 unknown
        batch.arbitration_id  # uint32 (n,)
        batch.is_fd           # bool (n,)
        batch.dlc             # uint8 (n,)    data length in *bytes* (0..64), not the DLC code
        batch.data            # uint8 (n, 64) payload, zero padded
        batch.flags           # uint8 (n,)    FLAG_ERROR | FLAG_REMOTE | FLAG_EXTENDED

BLF files are read by :mod:`locomon_edge.blf` (numba, no python-can import; the same frames as
python-can's reader, ~9x less CPU: 0.12 s for the 108 s paper case); ASC and candump logs by python-can.

Bus numbers: python-can reports BLF/ASC channels as 0-based integers (BLF channel 1 -> 0);
candump logs name the interface (``can1``, ``vcan0``): the trailing digits give the number.
Error and remote frames are kept and flagged, so the assembler can count them.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

FRAME_DATA_BYTES = 64
FLAG_ERROR = 0x01
FLAG_REMOTE = 0x02
FLAG_EXTENDED = 0x04
SUFFIXES = (".blf", ".asc", ".log")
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


def messages_to_batch(messages: list) -> FrameBatch:
    """Pack python-can Messages into a :class:`FrameBatch` (payloads truncated/padded to 64 bytes)."""
    n = len(messages)
    ts = np.fromiter((m.timestamp for m in messages), np.float64, n)
    ids = np.fromiter((m.arbitration_id for m in messages), np.uint32, n)
    fd = np.fromiter((m.is_fd for m in messages), bool, n)
    flags = np.fromiter(
        ((FLAG_ERROR if m.is_error_frame else 0) | (FLAG_REMOTE if m.is_remote_frame else 0)
         | (FLAG_EXTENDED if m.is_extended_id else 0) for m in messages), np.uint8, n)
    numbers: dict = {}
    ch = np.fromiter((numbers[c] if c in numbers else numbers.setdefault(c, bus_number(c))
                      for c in (m.channel for m in messages)), np.int16, n)
    datas = [bytes(m.data or b"")[:FRAME_DATA_BYTES] for m in messages]
    dlc = np.fromiter((len(d) for d in datas), np.uint8, n)
    pad = bytes(FRAME_DATA_BYTES)
    buf = b"".join(d if len(d) == FRAME_DATA_BYTES else d + pad[len(d):] for d in datas)
    data = np.frombuffer(buf, dtype=np.uint8).reshape(n, FRAME_DATA_BYTES).copy()
    return FrameBatch(ts, ch, ids, fd, dlc, data, flags)


def _reader(path: Path):
    import can

    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"{path}: unsupported recording type {suffix!r}; expected one of {list(SUFFIXES)}")
    if not path.is_file():
        raise InputError(f"{path}: recording not found")
    try:
        return can.LogReader(str(path))
    except Exception as e:  # python-can raises various errors for broken headers
        raise InputError(f"{path}: cannot open recording: {e}") from e


def iter_frame_batches(path: str | Path, batch_size: int = 4096) -> Iterator[FrameBatch]:
    """Yield the frames of a .blf, .asc or candump .log recording in file order, ``batch_size``
    frames at a time (the last batch may be shorter). Raises InputError naming the file when it
    cannot be read; a corrupt or truncated file yields the frames read so far, then raises
    InputError.

    BLF goes through the fast reader :mod:`locomon_edge.blf` (the same frames as python-can's
    reader, see :func:`iter_frame_batches_python_can`), the text logs through python-can; with
    ``LOCOMON_BLF_READER=python-can`` in the environment BLF goes through python-can too (A/B
    benchmarks, or a file the fast reader refuses)."""
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    path = Path(path)
    if path.suffix.lower() == ".blf" and os.environ.get("LOCOMON_BLF_READER", "fast") != "python-can":
        if not path.is_file():
            raise InputError(f"{path}: recording not found")
        from .blf import iter_blf_batches

        yield from iter_blf_batches(path, batch_size)
    else:
        yield from _iter_python_can(path, batch_size)


def iter_frame_batches_python_can(path: str | Path, batch_size: int = 4096) -> Iterator[FrameBatch]:
    """:func:`iter_frame_batches` through python-can's readers and :func:`messages_to_batch` (the
    reference the fast BLF reader is tested against, and the path of .asc and .log files)."""
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    yield from _iter_python_can(Path(path), batch_size)


def _iter_python_can(path: Path, batch_size: int) -> Iterator[FrameBatch]:
    reader = _reader(path)
    pending: list = []
    try:
        try:
            for msg in reader:
                pending.append(msg)
                if len(pending) >= batch_size:
                    yield messages_to_batch(pending)
                    pending = []
        except Exception as e:  # noqa: BLE001  corrupt container (zlib.error, BLFParseError, struct.error), bad line
            # keep what was read, then say what failed
            if pending:
                yield messages_to_batch(pending)
                pending = []
            raise InputError(f"{path}: unreadable recording after the frames read so far: {e!r}") from e
        if pending:
            yield messages_to_batch(pending)
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def read_frames(path: str | Path) -> FrameBatch:
    """The whole recording as one batch (small files, tests)."""
    return FrameBatch.concat(list(iter_frame_batches(path, 65536)))


def write_frames(path: str | Path, batch: FrameBatch) -> None:
    """Write a batch to a .blf, .asc or candump .log file (tests, tools/replay)."""
    import can

    path = Path(path)
    writer = can.Logger(str(path))
    try:
        for i in range(len(batch)):
            n = int(batch.dlc[i])
            writer.on_message_received(
                can.Message(
                    timestamp=float(batch.timestamp[i]),
                    arbitration_id=int(batch.arbitration_id[i]),
                    is_extended_id=bool(batch.flags[i] & FLAG_EXTENDED),
                    is_fd=bool(batch.is_fd[i]),
                    bitrate_switch=bool(batch.is_fd[i]),
                    is_error_frame=bool(batch.flags[i] & FLAG_ERROR),
                    is_remote_frame=bool(batch.flags[i] & FLAG_REMOTE),
                    dlc=n,
                    data=bytes(batch.data[i, :n]) if not batch.flags[i] & FLAG_REMOTE else None,
                    channel=int(batch.channel[i]) if path.suffix.lower() != ".log" else f"can{int(batch.channel[i])}",
                )
            )
    finally:
        writer.stop()
