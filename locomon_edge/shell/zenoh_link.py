"""The daemon's Zenoh session: publishing with congestion control DROP, queryables and
subscribers whose callbacks only hand work to the event loop.

Sessions open from a JSON5 file (config/zenoh-vehicle.json5); ``listen`` / ``connect`` lists
replace its endpoints (:func:`locomon_edge.zsession.zenoh_config`). Every put uses
``CongestionControl.DROP``: BLOCK would stall ``put()`` for up to 5 s on a slow peer and the
1 kHz path with it. Zenoh runs callbacks on its own threads,
which share the GIL with the loop, so they call ``loop.call_soon_threadsafe`` and return.
Everything declared is undeclared in :meth:`close` (a declared callback subscriber can hang the
process at exit otherwise).
"""

from __future__ import annotations

import json
import logging

from ..zsession import loopback_config, zenoh_config  # noqa: F401 - the daemon's and the demo's configs

log = logging.getLogger(__name__)


class ZenohLink:
    def __init__(self, conf, prefix: str, loop):
        import zenoh

        self._z = zenoh
        self.session = zenoh.open(conf)
        self.prefix = prefix.rstrip("/")
        self.loop = loop
        self._declared: list = []
        self._publishers: dict[str, object] = {}
        self.puts = 0
        self.put_errors = 0
        self.callbacks_dropped = 0

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}" if suffix else self.prefix

    def _publisher(self, key: str):
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                encoding=self._z.Encoding.APPLICATION_JSON,
                congestion_control=self._z.CongestionControl.DROP,
            )
            self._publishers[key] = pub
            self._declared.append(pub)
        return pub

    def matched(self, suffix: str) -> bool:
        """True when a subscriber for ``<prefix>/<suffix>`` is known to this session (a put made
        before the peer's subscription has arrived reaches nobody); True if it cannot be asked."""
        try:
            return bool(self._publisher(self.key(suffix)).matching_status.matching)
        except Exception:  # noqa: BLE001 - closed session, older zenoh: do not hold a publication back
            return True

    def put(self, suffix: str, obj, payload: bytes | None = None) -> bool:
        """Publish ``obj`` as JSON (or raw ``payload``) on ``<prefix>/<suffix>``; never blocks."""
        key = self.key(suffix)
        try:
            pub = self._publisher(key)
            pub.put(payload if payload is not None else json.dumps(obj, separators=(",", ":")).encode())
            self.puts += 1
            return True
        except Exception as e:  # zenoh raises ZError on a closed session
            self.put_errors += 1
            log.debug("put %s failed: %s", key, e)
            return False

    def _to_loop(self, handler):
        loop = self.loop

        def callback(item):
            try:
                loop.call_soon_threadsafe(handler, item)
            except RuntimeError:  # loop closed during shutdown
                self.callbacks_dropped += 1
                drop = getattr(item, "drop", None)
                if drop is not None:
                    drop()

        return callback

    def declare_queryable(self, suffix: str, handler) -> None:
        """``handler(query)`` runs on the loop; it must reply and then ``query.drop()``."""
        q = self.session.declare_queryable(self.key(suffix), self._to_loop(handler), complete=True)
        self._declared.append(q)

    def declare_subscriber(self, suffix: str, handler) -> None:
        s = self.session.declare_subscriber(self.key(suffix), self._to_loop(handler))
        self._declared.append(s)

    def close(self) -> None:
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - already undeclared / session gone
                pass
        self._declared.clear()
        self._publishers.clear()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
