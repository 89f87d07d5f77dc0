"""Checkpoint form of the core's state: nested dicts of arrays and scalars <-> one flat
``{"a/b/c": numpy array}`` mapping that ``np.savez`` writes and reads."""

from __future__ import annotations

import numpy as np


def flatten(d: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts -> ``{"parent/child": np.array(value)}``."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, key))
        else:
            out[key] = np.array(v)
    return out


def unflatten(flat: dict) -> dict:
    """The inverse of :func:`flatten` (values stay numpy arrays; see :func:`restore`)."""
    root: dict = {}
    for key, v in flat.items():
        node = root
        *parents, last = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    return root


def restore(d: dict) -> dict:
    """numpy 0-d arrays back to Python scalars, string arrays back to lists."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = restore(v)
            continue
        a = np.asarray(v)
        if a.dtype.kind in "US":
            out[k] = [str(x) for x in a.ravel()] if a.ndim else str(a)
        elif a.ndim == 0:
            out[k] = a.item()
        else:
            out[k] = a
    return out
