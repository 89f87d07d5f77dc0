"""locomon_edge.frames.recordings: recorded CAN logs -> numpy frame batches, for every supported
container; the suffix -> reader table."""

from __future__ import annotations

import numpy as np
import pytest

from locomon_edge.errors import InputError, LocomonError
from locomon_edge.frames.batch import FLAG_ERROR, FrameBatch, bus_number
from locomon_edge.frames.blf import BlfReader
from locomon_edge.frames.recordings import (
    RECORDING_READERS,
    PythonCanReader,
    iter_frame_batches,
    read_frames,
    reader_for,
    write_frames,
)


def sample_batch(n=25, seed=0) -> FrameBatch:
    rng = np.random.default_rng(seed)
    b = FrameBatch(
        1.7e9 + np.arange(n) * 1e-3,
        (np.arange(n) % 2).astype(np.int16),
        np.where(np.arange(n) % 2, 0x120, 0x110).astype(np.uint32),
        np.ones(n, bool),
        np.full(n, 64, np.uint8),
        rng.integers(0, 256, (n, 64), dtype=np.uint8),
        np.zeros(n, np.uint8),
    )
    b.dlc[3] = 8  # a classic frame
    b.is_fd[3] = False
    b.data[3, 8:] = 0
    b.dlc[5] = 12  # a short FD frame
    b.data[5, 12:] = 0
    b.flags[7] = FLAG_ERROR
    b.arbitration_id[7] = 0
    b.dlc[7] = 8
    b.is_fd[7] = False
    b.data[7, 8:] = 0
    return b


@pytest.mark.parametrize("suffix", [".blf", ".log", ".asc"])
def test_round_trip(tmp_path, suffix):
    b = sample_batch()
    path = tmp_path / f"rec{suffix}"
    write_frames(path, b)
    r = read_frames(path)
    assert len(r) == len(b)
    for f in ("channel", "arbitration_id", "is_fd", "dlc", "data", "flags"):
        got, want = getattr(r, f), getattr(b, f)
        if suffix in (".log", ".asc"):  # python-can drops error frames' bus and data in text logs
            got, want = got[b.flags == 0], want[b.flags == 0]
        np.testing.assert_array_equal(got, want, err_msg=f)
    np.testing.assert_array_equal(r.flags & FLAG_ERROR, b.flags & FLAG_ERROR)
    if suffix != ".asc":  # ASC stores times relative to its start
        np.testing.assert_allclose(r.timestamp, b.timestamp, atol=2e-6)
    else:
        np.testing.assert_allclose(np.diff(r.timestamp), np.diff(b.timestamp), atol=2e-6)


def test_batches_cover_the_file_in_order(tmp_path):
    b = sample_batch(103)
    path = tmp_path / "rec.blf"
    write_frames(path, b)
    sizes = [len(x) for x in iter_frame_batches(path, batch_size=10)]
    assert sizes == [10] * 10 + [3]
    r = FrameBatch.concat(list(iter_frame_batches(path, batch_size=10)))
    np.testing.assert_array_equal(r.data, b.data)


def test_bus_numbers():
    assert [bus_number(c) for c in (0, 1, "can1", "vcan0", "1", None, "any")] == [0, 1, 1, 0, 1, -1, -1]


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        list(iter_frame_batches(tmp_path / "missing.blf"))
    with pytest.raises(InputError, match="unsupported"):
        list(iter_frame_batches(tmp_path / "x.mp3"))
    junk = tmp_path / "junk.blf"
    junk.write_bytes(b"this is not a BLF file" * 10)
    with pytest.raises(InputError, match="junk.blf"):
        list(iter_frame_batches(junk))


def test_blf_fast_reader_equals_python_can_reader(tmp_path):
    """.blf goes through the fast reader; python-can's stays as the reference (test_blf.py)."""
    b = sample_batch(300)
    path = tmp_path / "rec.blf"
    write_frames(path, b)
    fast = list(iter_frame_batches(path, 64))
    ref = list(iter_frame_batches(path, 64, reader=PythonCanReader))
    assert [len(x) for x in fast] == [len(x) for x in ref] == [64] * 4 + [44]
    for f in ("timestamp", "channel", "arbitration_id", "is_fd", "dlc", "data", "flags"):
        got, want = getattr(FrameBatch.concat(fast), f), getattr(FrameBatch.concat(ref), f)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want, err_msg=f)


def test_python_can_path_reports_a_bad_line_after_the_frames_before(tmp_path):
    b = sample_batch(20)
    path = tmp_path / "rec.log"
    write_frames(path, b)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:10] + ["(1700000000.5) can0 12#zz"] + lines[10:]) + "\n")
    got = []
    with pytest.raises(InputError, match="rec.log"):
        for x in iter_frame_batches(path, 4):
            got.append(x)
    assert sum(len(x) for x in got) == 10


def test_argument_and_environment_select_the_python_can_blf_reader(tmp_path, monkeypatch):
    path = tmp_path / "rec.blf"
    write_frames(path, sample_batch(10))
    truncated = tmp_path / "cut.blf"
    truncated.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(InputError, match="truncated"):  # only the fast reader notices a truncated file
        list(iter_frame_batches(truncated))
    assert len(read_frames(truncated, reader=PythonCanReader)) == len(read_frames(path)) - 1
    monkeypatch.setenv("LOCOMON_BLF_READER", "python-can")
    assert reader_for(truncated) is PythonCanReader
    assert len(read_frames(truncated)) == len(read_frames(path)) - 1


def test_each_suffix_has_its_reader(monkeypatch):
    monkeypatch.delenv("LOCOMON_BLF_READER", raising=False)
    assert RECORDING_READERS == {".blf": BlfReader, ".asc": PythonCanReader, ".log": PythonCanReader}
    for suffix, reader in RECORDING_READERS.items():
        assert reader_for(f"rec{suffix}") is reader
        assert reader_for(f"REC{suffix.upper()}") is reader  # suffixes are matched in lower case
        assert callable(getattr(reader, "iter_batches", None))


def test_unknown_suffix_is_one_error_naming_it_and_the_supported_ones(tmp_path):
    path = tmp_path / "rec.mf4"
    path.write_bytes(b"")
    for call in (lambda: reader_for(path), lambda: list(iter_frame_batches(path))):
        with pytest.raises(LocomonError) as e:
            call()
        assert isinstance(e.value, InputError)
        assert str(e.value) == f"{path}: unsupported recording type '.mf4'; expected one of ['.blf', '.asc', '.log']"
