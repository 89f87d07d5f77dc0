"""Stage-by-stage oracle of the fused motion chain (:func:`locomon_edge.dsp.motion_chain_block`).

The fused kernel runs all six stages tick by tick on tick-local state layouts; this oracle runs
each stage over the whole block, one after the other, with the single-stage kernels interpreted
by Python (``.py_func``), on the classes' state layouts ``sos_state (n_sections, n_ch, 2)`` and
``fo_state (5, n_ch, 2)``.
"""

import numpy as np

from locomon_edge.dsp import first_order_block, sos_filter_block

_sos = sos_filter_block.py_func
_first_order = first_order_block.py_func


def motion_chain_block(sos, sos_state, integ, hp, fo_state, x, out0, out1, out2):
    """u = F[x]; out0 = Tl Tl u, out1 = Hc Tl u, out2 = Hc Hc u (states updated in place)."""
    n_ticks, n_ch = x.shape
    u = np.empty((n_ticks, n_ch))
    _sos(sos, sos_state, x, u)
    v1 = np.empty_like(u)
    _first_order(integ, fo_state[0], u, v1)
    _first_order(integ, fo_state[1], v1, out0)
    _first_order(hp, fo_state[2], v1, out1)
    w = np.empty_like(u)
    _first_order(hp, fo_state[3], u, w)
    _first_order(hp, fo_state[4], w, out2)
