"""Plain-Python and numpy formulations of the sensor-health kernels in
:mod:`locomon_edge.diagnosis.sensors`.

``accumulate_block`` accumulates with a per-channel validity mask in plain Python;
``accumulate_ticks`` masks each channel by its bogie's frame validity with numpy fancy indexing
and hands the masked block to ``accumulate_block``; ``judge_window`` is the vectorised numpy
judgement the numba kernel replaced (peer medians by ``np.median`` on the finite peer stds, the
reference as ``None`` when there is none).
"""

import math

import numpy as np

from locomon_edge.diagnosis.sensors import _COUNT, _LAST, _MAXRUN, _NAN, _RANGE, _RUN, _S1, _S2


def accumulate_block(values, valid, range_m_s2, at_range_fraction, acc):
    """Window statistics in place: values (n, c), valid (n, c) bool (False: sample ignored),
    range_m_s2 (c,), acc (N_ACC, c) as in :func:`locomon_edge.diagnosis.sensors.accumulate_ticks`."""
    n, c = values.shape
    for i in range(n):
        for j in range(c):
            if not valid[i, j]:
                continue
            x = float(values[i, j])
            if math.isnan(x):
                acc[_NAN, j] += 1.0
                acc[_RUN, j] = 0.0
                acc[_LAST, j] = math.nan
                continue
            acc[_COUNT, j] += 1.0
            acc[_S1, j] += x
            acc[_S2, j] += x * x
            if abs(x) >= at_range_fraction * range_m_s2[j]:
                acc[_RANGE, j] += 1.0
            acc[_RUN, j] = acc[_RUN, j] + 1.0 if x == acc[_LAST, j] else 1.0
            acc[_LAST, j] = x
            acc[_MAXRUN, j] = max(acc[_MAXRUN, j], acc[_RUN, j])


def accumulate_ticks(values, valid, start, bogie_col, at_range_m_s2, acc, bogie_valid, max_ticks):
    """Same contract as :func:`locomon_edge.diagnosis.sensors.accumulate_ticks`."""
    n = values.shape[0]
    stop = max(start, min(n, start + max_ticks))
    for i in range(start, stop):
        bogie_valid += np.asarray(valid[i], dtype=np.int64)
    cols = np.asarray(valid, dtype=bool)[start:stop][:, bogie_col]
    # accumulate_block's rule with the range threshold already scaled (fraction 1.0)
    accumulate_block(values[start:stop], cols, at_range_m_s2, 1.0, acc)
    return stop - start


def judge_window(acc, fitted, peers, n_peers, baseline_std, has_baseline, missing_fraction, stuck_ticks,
                 saturated_fraction, dead_std_m_s2, noisy_ratio, raise_windows, clear_windows,
                 last_std, bad_windows, good_windows, candidate, confirm, clear):
    """Same contract as :func:`locomon_edge.diagnosis.sensors.judge_window`."""
    a = acc
    count, nan = a[_COUNT], a[_NAN]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = a[_S1] / count
        std = np.sqrt(np.maximum(a[_S2] / count - mean * mean, 0.0))
    last_std[:] = np.where(count > 1, std, np.nan)
    confirm[:] = 0
    clear[:] = False
    for j in range(len(count)):
        if not fitted[j]:
            continue
        total = count[j] + nan[j]
        if total == 0:
            continue
        if nan[j] / total > missing_fraction:
            cond = 1
        elif a[_MAXRUN, j] >= stuck_ticks:
            cond = 2
        elif count[j] and a[_RANGE, j] / count[j] > saturated_fraction:
            cond = 3
        else:
            cond = 0
            peer_std = last_std[peers[j, : n_peers[j]]]
            peer_std = peer_std[np.isfinite(peer_std)]
            ref = float(baseline_std[j]) if has_baseline[j] else None
            if ref is None and len(peer_std) >= 2:
                ref = float(np.median(peer_std))
            if ref is not None and std[j] < dead_std_m_s2 and ref > 10 * dead_std_m_s2:
                cond = 4
            elif ref is not None and ref > 0 and std[j] > noisy_ratio * ref:
                cond = 5
        if cond:
            bad_windows[j] = bad_windows[j] + 1 if cond == candidate[j] else 1
            candidate[j] = cond
            good_windows[j] = 0
            if bad_windows[j] >= raise_windows:
                confirm[j] = cond
        else:
            bad_windows[j] = 0
            candidate[j] = 0
            good_windows[j] += 1
            clear[j] = good_windows[j] >= clear_windows
