"""Plain-Python references for :mod:`locomon_edge.frames` (imported only by tests)."""

from __future__ import annotations

import numpy as np

from locomon_edge.frames.codec import CRC_TABLE


def crc16_ccitt(data: bytes, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) of ``data``, bit
    by bit (no table: it checks the codec's table as well as its kernel)."""
    crc = init
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def crc16_ccitt_rows_numpy(rows: np.ndarray, init: int = 0xFFFF) -> np.ndarray:
    """Numpy twin of :func:`locomon_edge.frames.codec.crc16_ccitt_rows` (a vectorised pass per byte
    column instead of a loop per row)."""
    crc = np.full(rows.shape[0], init, dtype=np.uint32)
    table = CRC_TABLE.astype(np.uint32)
    for j in range(rows.shape[1]):
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ rows[:, j]) & 0xFF]
    return crc.astype(np.uint16)
