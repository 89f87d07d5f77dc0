"""Collect-all-errors readers for plain mappings (the parsed YAML).

Every parser of a config section takes a :class:`Section` and reads typed values from it.
A bad value is recorded as ``"<key.path>: <message> (got <value>)"`` and a fallback is
returned, so that parsing continues and *all* problems are reported at once. The caller
raises :class:`~locomon_edge.errors.ConfigError` at the end if any problem was recorded.

This module is pure: no yaml import; it works on dicts/lists/scalars. It is public API: the
simulator's scenario files (``tools/simulator/scenario.py``) and the DBC generator
(``tools/make_dbc.py``) parse their own inputs with it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from .errors import ConfigError

_MISSING = object()


class Problems:
    """An accumulating list of ``key: message`` strings."""

    def __init__(self, source: str = "config"):
        self.source = source
        self.items: list[str] = []

    def add(self, path: str, message: str) -> None:
        item = f"{path}: {message}" if path else message
        if item not in self.items:  # a template expanded per bogie reports once
            self.items.append(item)

    def __bool__(self) -> bool:
        return bool(self.items)

    def raise_if_any(self) -> None:
        if self.items:
            raise ConfigError(self.items, self.source)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class Section:
    """A view of one mapping at ``path``; typed getters record problems instead of raising."""

    def __init__(self, data: Any, path: str, problems: Problems):
        self.path = path
        self.problems = problems
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            problems.add(path or "<top>", f"must be a mapping (got {_show(data)})")
            data = {}
        self.data: Mapping[str, Any] = data
        self._read: set[str] = set()
        self._missing: list[str] = []

    # -- helpers -----------------------------------------------------------------
    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def _raw(self, name: str, default: Any) -> Any:
        self._read.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            self.problems.add(self.key(name), "missing required key")
            self._missing.append(name)
            return _MISSING
        return default

    def error(self, name: str, message: str) -> None:
        self.problems.add(self.key(name), message)

    # -- typed getters --------------------------------------------------------------
    def section(self, name: str, default: Any = _MISSING) -> "Section":
        raw = self._raw(name, default)
        return Section({} if raw is _MISSING else raw, self.key(name), self.problems)

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        raw = self._raw(name, default)
        return None if raw is _MISSING else raw

    def str(self, name: str, default: Any = _MISSING, choices: Iterable[str] | None = None) -> str:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return ""
        if not isinstance(raw, str):
            self.error(name, f"must be a string (got {_show(raw)})")
            return ""
        if choices is not None:
            choices = list(choices)
            if raw not in choices:
                self.error(name, f"must be one of {choices} (got {_show(raw)})")
        return raw

    def bool(self, name: str, default: Any = _MISSING) -> bool:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return False
        if not isinstance(raw, bool):
            self.error(name, f"must be true or false (got {_show(raw)})")
            return False
        return raw

    def int(self, name: str, default: Any = _MISSING, min: int | None = None, max: int | None = None) -> int:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return 0
        if isinstance(raw, bool) or not isinstance(raw, int):
            self.error(name, f"must be an integer (got {_show(raw)})")
            return 0
        self._check_range(name, raw, min, max)
        return raw

    def float(
        self,
        name: str,
        default: Any = _MISSING,
        min: float | None = None,
        max: float | None = None,
        positive: bool = False,
    ) -> float:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return math.nan
        value = self._as_float(name, raw)
        if value is None:
            return math.nan
        if positive and not value > 0:
            self.error(name, f"must be > 0 (got {_show(raw)})")
        self._check_range(name, value, min, max)
        return value

    def floats(self, name: str, default: Any = _MISSING, length: int | None = None) -> tuple[float, ...]:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return ()
        if not isinstance(raw, (list, tuple)):
            self.error(name, f"must be a list of numbers (got {_show(raw)})")
            return ()
        out = []
        for i, item in enumerate(raw):
            value = self._as_float(f"{name}[{i}]", item)
            out.append(math.nan if value is None else value)
        if length is not None and len(out) != length:
            self.error(name, f"must have {length} numbers (got {len(out)})")
        return tuple(out)

    def strs(self, name: str, default: Any = _MISSING) -> tuple[str, ...]:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return ()
        if not isinstance(raw, (list, tuple)) or not all(isinstance(s, str) for s in raw):
            self.error(name, f"must be a list of strings (got {_show(raw)})")
            return ()
        return tuple(raw)

    def list(self, name: str, default: Any = _MISSING) -> list[Any]:
        raw = self._raw(name, default)
        if raw is _MISSING:
            return []
        if not isinstance(raw, (list, tuple)):
            self.error(name, f"must be a list (got {_show(raw)})")
            return []
        return list(raw)

    def items(self) -> list[tuple[str, Any]]:
        self._read.update(self.data.keys())
        return list(self.data.items())

    def reject_unknown(self) -> None:
        """Record every key that no getter asked for (catches typos such as ``mass_kgs``)."""
        import difflib

        for name in self.data:
            if name in self._read:
                continue
            close = difflib.get_close_matches(str(name), self._missing, n=1, cutoff=0.75)
            if close:
                # one message for a misspelt key, not "missing" plus "unknown"
                old = f"{self.key(close[0])}: missing required key"
                if old in self.problems.items:
                    i = self.problems.items.index(old)
                    self.problems.items[i] = f"{old} (found unknown key {str(name)!r}: misspelt?)"
                    continue
            self.problems.add(self.key(str(name)), "unknown key")

    # -- internals --------------------------------------------------------------------
    def _as_float(self, name: str, raw: Any) -> float | None:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            hint = ""
            if isinstance(raw, str) and any(c.isalpha() for c in raw):
                hint = "; give a plain number in the unit the key names"
            self.error(name, f"must be a number (got {_show(raw)}){hint}")
            return None
        value = float(raw)
        if not math.isfinite(value):
            self.error(name, f"must be finite (got {_show(raw)})")
            return None
        return value

    def _check_range(self, name: str, value: float, lo: float | None, hi: float | None) -> None:
        if lo is not None and value < lo:
            self.error(name, f"must be >= {lo} (got {_show(value)})")
        if hi is not None and value > hi:
            self.error(name, f"must be <= {hi} (got {_show(value)})")
