"""The daemon's query executor: bounded, a query beyond its backlog refused with an error reply
and counted, queries never answered at shutdown dropped; and its counter in the health topic."""

from __future__ import annotations

import threading

from locomon_edge.shell.handlers import QueryExecutor, ZenohHandlers


class FakeQuery:
    """What the handlers use of a zenoh Query: replies, drop, ``with query:``."""

    def __init__(self):
        self.errors: list[bytes] = []
        self.dropped = 0

    def reply_err(self, payload: bytes) -> None:
        self.errors.append(payload)

    def drop(self) -> None:
        self.dropped += 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.drop()


def test_a_query_beyond_the_backlog_is_refused_and_counted():
    release = threading.Event()
    started = threading.Semaphore(0)

    def slow(query):
        started.release()
        release.wait(10)
        query.drop()

    ex = QueryExecutor(workers=2, backlog=3)
    with ex:
        queries = [FakeQuery() for _ in range(7)]
        taken = [ex.submit(slow, q) for q in queries]
        assert taken == [True] * 5 + [False] * 2
        assert ex.refused == 2
        assert started.acquire(timeout=10) and started.acquire(timeout=10)  # both workers busy
        release.set()
    assert all(q.dropped == 1 for q in queries[:5])
    assert ex.submit(slow, FakeQuery()) is False and ex.refused == 3  # shut down: refused too


def test_queries_still_waiting_at_shutdown_are_dropped():
    release = threading.Event()

    def slow(query):
        release.wait(10)
        query.drop()

    ex = QueryExecutor(workers=1, backlog=4)
    queries = [FakeQuery() for _ in range(4)]
    for q in queries:
        assert ex.submit(slow, q)
    threading.Timer(0.2, release.set).start()
    ex.shutdown()
    assert [q.dropped for q in queries] == [1, 1, 1, 1]  # one answered, three cancelled and dropped


def test_a_refused_query_gets_an_error_reply():
    ex = QueryExecutor(workers=1, backlog=0)
    block = threading.Event()
    handlers = ZenohHandlers(daemon=None, queries=ex)
    try:
        assert ex.submit(lambda q: block.wait(10), FakeQuery())
        q = FakeQuery()
        handlers.on_outbox_query(q)
        assert q.dropped == 1 and b"refused" in q.errors[0]
    finally:
        block.set()
        ex.shutdown()
    assert ex.refused == 1


def test_health_counts_refused_queries(tmp_path):
    from locomon_edge.config import load_config
    from tests.robustness._daemon import offline_daemon

    config = load_config()

    class Link:
        puts = put_errors = 0

    d = offline_daemon(config, tmp_path)
    try:
        d.link = Link()
        d.queries = QueryExecutor()
        d.queries.refused = 3
        assert d.health()["zenoh"] == {"puts": 0, "put_errors": 0, "queries_refused": 3}
    finally:
        d.queries.shutdown()
        d.outbox.close()
