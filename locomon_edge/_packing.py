"""Flat state buffers with a layout table: how a kernel with much state takes it in few arguments.

A kernel's arrays live in one flat buffer per dtype; an int64 layout table has one row per field,
``(offset, rows, cols)`` in the columns ``L_OFF, L_ROWS, L_COLS``. The kernel carves each field's
view with :func:`vec` or :func:`mat` (inlined, so a view costs nothing), and the owning class holds
numpy views of the same memory under readable names. A jitted call costs per argument, so this
keeps the call cheap and the signature short (``ticks.py``, ``core/fused_kernel.py``).
"""

from __future__ import annotations

from numba import njit

L_OFF, L_ROWS, L_COLS = range(3)  # columns of the layout table


@njit(inline="always", cache=True)
def vec(buf, lay, f):
    """Field ``f`` of the layout table: a vector view of its buffer."""
    o = lay[f, L_OFF]
    return buf[o:o + lay[f, L_ROWS]]


@njit(inline="always", cache=True)
def mat(buf, lay, f):
    """Field ``f`` of the layout table: a matrix view (L_ROWS x L_COLS) of its buffer."""
    o = lay[f, L_OFF]
    r = lay[f, L_ROWS]
    c = lay[f, L_COLS]
    return buf[o:o + r * c].reshape((r, c))
