"""The frame pipeline: blocks cut at the diagnosis instants, the callbacks, and the restart
continuation (replay resume after the checkpoint's sample; live sample indices that never go
back). A stand-in processing records what the chain hands it, so these run without the core."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from locomon_edge.pipeline import FramePipeline, expected_bogie
from locomon_edge.ticks import BlockGrid, TickBlock, diagnosis_instant


class _Recorder:
    """What the pipeline needs of Processing: step / due / diagnose / sample_index / interval."""

    def __init__(self, interval: int = 100):
        self.config = SimpleNamespace(can=SimpleNamespace(sample_rate_hz=1000.0))
        self.interval = interval
        self.sample_index = -1
        self.stepped: list[TickBlock] = []
        self.diagnosed_at: list[int] = []
        self._next: int | None = None

    def step(self, blk) -> None:
        self.stepped.append(blk)
        self.sample_index = int(blk.sample_index[-1])

    def due(self) -> bool:
        if self.sample_index < 0:
            return False
        if self._next is None:
            self._next = (self.sample_index // self.interval + 1) * self.interval
            return False
        return self.sample_index >= self._next

    def diagnose(self, utc=None) -> list:
        self._next = (self.sample_index // self.interval + 1) * self.interval
        self.diagnosed_at.append(self.sample_index)
        return [("diagnosed", self.sample_index, utc)]


def _block(first: int, n: int, reset: bool = False, n_ch: int = 3, nb: int = 2) -> TickBlock:
    idx = np.arange(first, first + n, dtype=np.int64)
    return TickBlock(idx, np.full((n, n_ch), float(first)), np.ones((n, nb), bool), np.zeros((n, nb), np.uint8), reset)


def test_diagnosis_instants_do_not_depend_on_how_the_ticks_were_cut():
    """Merged blocks of any size are cut so that the diagnosis sees the same samples as 10-tick
    blocks do: the instants of the daemon's grid. (Off the grid, a block must end on a cell or
    be long enough to hold an instant: a 37-tick block ending at 406 would be diagnosed there.)"""
    runs = {}
    for size, grid in ((10, None), (30, None), (250, None), (1000, None), (37, BlockGrid(10))):
        proc = _Recorder()
        seen = []
        pipe = FramePipeline(proc, None, grid, cell_ticks=10, on_block=lambda b, f, l: seen.append((f, l)))
        pipe.push_blocks(_block(a, min(size, 1000 - a), a == 0) for a in range(0, 1000, size))
        pipe.flush(final_diagnosis=False)
        runs[size] = proc.diagnosed_at
        assert [(int(b.sample_index[0]), int(b.sample_index[-1])) for b in proc.stepped] == seen
        assert [e[1] for e in pipe.events] == proc.diagnosed_at  # no on_diagnosis: kept in events
    want = [diagnosis_instant(m, 100, 10) for m in range(1, 10)]
    assert all(v == want for v in runs.values()), runs


def test_on_the_grid_blocks_end_on_cells_and_the_tail_is_flushed():
    proc = _Recorder()
    events = []
    after = []
    pipe = FramePipeline(proc, None, BlockGrid(10), on_diagnosis=events.append, after_block=after.append)
    pipe.push_blocks([_block(0, 13, True), _block(13, 11)])
    assert [len(b) for b in proc.stepped] == [10, 10]
    pipe.flush()  # the pending 4 ticks, then one more diagnosis
    assert [len(b) for b in proc.stepped] == [10, 10, 4] and len(after) == 3
    assert events[-1] == [("diagnosed", 23, None)]  # no frame seen: no UTC


def test_expected_bogie_of_each_frame_from_its_bus():
    got = expected_bogie(np.array([0, 1, 2, 1, -1], np.int16), {0: 0, 1: 1})
    np.testing.assert_array_equal(got, [0, 1, -1, 1, -1])


def test_replay_resume_drops_the_checkpointed_ticks_and_continues_without_reset():
    proc = _Recorder()
    pipe = FramePipeline(proc, None, None, cell_ticks=10)
    pipe.plan_continuation(149, None, same_recording=True)
    assert proc.sample_index == 149 and pipe.resume_after == 149
    pipe.push_blocks([_block(100, 30, True), _block(130, 40)])
    out = proc.stepped
    assert [int(b.sample_index[0]) for b in out] == [150]  # 100..149 dropped (in the checkpoint)
    assert out[0].reset is False  # the filters continue from the checkpointed state
    assert len(out[0]) == 20 and pipe.resume_after is None
    pipe.push_blocks([_block(170, 10, True)])  # a real reset later is kept
    assert out[-1].reset is True and int(out[-1].sample_index[0]) == 170
    # a recording whose first tick after the checkpoint is not S + 1 (a gap) restarts the filters
    proc2 = _Recorder()
    pipe2 = FramePipeline(proc2, None, None, cell_ticks=10)
    pipe2.plan_continuation(149, None, same_recording=True)
    pipe2.push_blocks([_block(160, 10, True)])
    assert proc2.stepped[0].reset is True and int(proc2.stepped[0].sample_index[0]) == 160


def test_live_indices_continue_after_the_checkpoint():
    """After a power cut the 16-bit counters restart the assembler near 0; the first frame's index
    moves by a multiple of 2^16 to the one nearest the checkpoint's sample plus the downtime."""
    proc = _Recorder()
    pipe = FramePipeline(proc, None, None, cell_ticks=10)
    floor = 5 * 65536 + 40_000
    now = time.time()
    pipe.plan_continuation(floor, now - 3.0, same_recording=False)  # written 3 s ago: about floor + 3000
    head = (floor + 3000) % 65536
    pipe._choose_index_offset(head, now)
    assert pipe.index_floor is None and pipe.index_offset % 65536 == 0
    assert head + pipe.index_offset == floor + 3000
    pipe.push_blocks([_block(head, 10, True)])
    first = proc.stepped[0]
    assert int(first.sample_index[0]) == floor + 3000 and first.reset is True  # a gap: filters restart
    # an unknown downtime (or a clock that went back) still gives an index after the checkpoint
    pipe.index_floor = (floor, now + 1e4)
    pipe._choose_index_offset(7, now)
    assert floor < 7 + pipe.index_offset <= floor + 65536
    pipe.index_floor = (floor, now)
    pipe._choose_index_offset(7, None)  # no wall clock given: at least S + 1
    assert floor < 7 + pipe.index_offset <= floor + 65536
