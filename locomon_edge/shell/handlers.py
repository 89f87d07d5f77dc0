"""The daemon's Zenoh queryables and command subscribers: the outbox page query, the raw-window
query, the depot's outbox acknowledgement, and the cab's and depot's alarm acknowledgement and
close.

Zenoh calls these on its own threads; :class:`~locomon_edge.shell.zenoh_link.ZenohLink` hands
them to the event loop first. The two queries read SQLite, so they are answered on the loop's
default executor, never on the loop thread; the commands are small and change the alarm book,
so they run on the loop thread. A malformed query gets an error reply, a malformed command a
warning: neither can stop the daemon."""

from __future__ import annotations

import asyncio
import json
import logging
import time

from .. import protocol

log = logging.getLogger("locomon_edge.daemon")


class ZenohHandlers:
    """What the daemon answers on Zenoh (see the module docstring). ``daemon`` gives the outbox,
    the link, the envelope, the processing and the alarm publication."""

    def __init__(self, daemon):
        self.daemon = daemon

    def declare(self, link) -> None:
        """Declare every queryable and subscriber on ``link``."""
        link.declare_queryable(protocol.OUTBOX, self.on_outbox_query)
        link.declare_queryable(protocol.RAW_ANY, self.on_raw_query)
        link.declare_subscriber(protocol.OUTBOX_ACK, self.on_outbox_ack)
        link.declare_subscriber(protocol.ALARM_ACK, self.on_alarm_ack)
        link.declare_subscriber(protocol.ALARM_CLOSE, self.on_alarm_close)

    # -- queries (answered off the loop thread) ------------------------------------------------
    def on_outbox_query(self, query) -> None:
        asyncio.get_running_loop().run_in_executor(None, self.answer_outbox, query)

    def answer_outbox(self, query) -> None:
        d = self.daemon
        try:
            params = query.parameters
            frm = int(params.get("from") or 0)
            limit = int(params.get("limit") or d.shell.outbox.page_size)
            kinds = tuple(k for k in (params.get("kind") or "").split(",") if k) or None
            page = d.outbox.read_page(frm, limit, kinds)
            query.reply(d.link.key(protocol.OUTBOX),
                        json.dumps(d.envelope(protocol.PAYLOAD_OUTBOX_PAGE, **page), separators=(",", ":")).encode())
        except Exception as e:  # noqa: BLE001 - a bad query gets an error reply, never a crash
            try:
                query.reply_err(f"bad outbox query: {e}".encode())
            except Exception:  # noqa: BLE001
                pass
        finally:
            query.drop()

    def on_raw_query(self, query) -> None:
        asyncio.get_running_loop().run_in_executor(None, self.answer_raw, query)

    def answer_raw(self, query) -> None:
        d = self.daemon
        try:
            seq = int(str(query.key_expr).rsplit("/", 1)[-1])
            got = d.outbox.read_raw_window(seq)
            if got is None:
                query.reply_err(f"no raw window for alarm {seq}".encode())
            else:
                meta, data = got
                query.reply(d.link.key(protocol.raw_suffix(seq)), data, attachment=json.dumps(meta).encode())
        except Exception as e:  # noqa: BLE001
            try:
                query.reply_err(f"bad raw query: {e}".encode())
            except Exception:  # noqa: BLE001
                pass
        finally:
            query.drop()

    # -- commands (on the loop thread) ------------------------------------------------------------
    def on_outbox_ack(self, sample) -> None:
        try:
            upto = int(json.loads(sample.payload.to_bytes())["upto"])
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring bad outbox ack: %s", e)
            return
        self.daemon.outbox.ack(upto)

    def on_alarm_ack(self, sample) -> None:
        try:
            alarm_id = str(json.loads(sample.payload.to_bytes())["alarm_id"])
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring bad alarm acknowledgement: %s", e)
            return
        d = self.daemon
        ev = d.processing.acknowledge(alarm_id, utc=time.time())
        if ev is not None:
            d.publish_alarm_event(ev)

    def on_alarm_close(self, sample) -> None:
        try:
            body = json.loads(sample.payload.to_bytes())
            alarm_id, action = str(body["alarm_id"]), str(body["action"])
            note = str(body.get("note", ""))
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring bad alarm close: %s", e)
            return
        d = self.daemon
        ev = d.processing.close(alarm_id, action, note, utc=time.time())
        if ev is not None:
            d.publish_alarm_event(ev)
