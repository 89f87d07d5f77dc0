"""The fast BLF reader against python-can's BLFReader (the reference) and against its Python twin.

Files are written by python-can (through ``recordings.write_frames`` or its BLFWriter) or built here byte
by byte (object kinds python-can does not write: 10 us timestamps, header version 2, CAN_MESSAGE2,
CAN_FD_MESSAGE_64, unknown object types and compression methods, padding, huge tick counts)."""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from locomon_edge.errors import InputError
from locomon_edge.frames import blf
from locomon_edge.frames.batch import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FrameBatch
from locomon_edge.frames.recordings import PythonCanReader, iter_frame_batches, write_frames

ROOT = Path(__file__).resolve().parents[3]
FIELDS = ("timestamp", "channel", "arbitration_id", "is_fd", "dlc", "data", "flags")


def assert_same(got: FrameBatch, want: FrameBatch) -> None:
    assert len(got) == len(want)
    for f in FIELDS:
        g, w = getattr(got, f), getattr(want, f)
        assert g.dtype == w.dtype and g.shape == w.shape, f
        np.testing.assert_array_equal(g, w, err_msg=f)


def read_both(path, batch_size=4096):
    """(fast batches, reference batches, fast error, reference error)."""
    out = []
    for reader in (None, PythonCanReader):
        got, err = [], None
        try:
            for b in iter_frame_batches(path, batch_size, reader=reader):
                got.append(b)
        except InputError as e:
            err = e
        out.append((got, err))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def assert_equal_to_python_can(path, batch_sizes=(1, 7, 4096)) -> FrameBatch:
    for bs in batch_sizes:
        fast, ref, err_fast, err_ref = read_both(path, bs)
        assert err_fast is None and err_ref is None
        assert [len(b) for b in fast] == [len(b) for b in ref]
        assert all(len(b) for b in fast)
        assert_same(FrameBatch.concat(fast), FrameBatch.concat(ref))
    return FrameBatch.concat(fast)


# -- files written by python-can --------------------------------------------------------------------

def mixed_batch(n: int, seed: int, t0: float) -> FrameBatch:
    """Classic and FD frames of every length, standard and extended ids, remote and error frames,
    buses -1..3, time steps from 1 us to 10 ms."""
    rng = np.random.default_rng(seed)
    fd = rng.random(n) < 0.6
    length = np.where(fd, rng.choice([0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64], n), rng.integers(0, 9, n))
    kind = rng.random(n)
    flags = np.zeros(n, np.uint8)
    flags[kind < 0.1] = FLAG_ERROR
    flags[(kind >= 0.1) & (kind < 0.2)] = FLAG_REMOTE
    ext = rng.random(n) < 0.4
    flags[ext] |= FLAG_EXTENDED
    err = (flags & FLAG_ERROR) != 0
    fd[err] = False
    length[err] = np.minimum(length[err], 8)
    ids = np.where(ext, rng.integers(0, 2**29, n), rng.integers(0, 2**11, n)).astype(np.uint32)
    data = rng.integers(0, 256, (n, 64), dtype=np.uint8)
    data[np.arange(64)[None, :] >= length[:, None]] = 0
    ts = t0 + np.cumsum(rng.choice([1e-6, 1e-4, 5e-4, 1e-3, 1e-2], n))
    ch = rng.integers(-1, 4, n).astype(np.int16)
    return FrameBatch(ts, ch, ids, fd, length.astype(np.uint8), data, flags)


@pytest.mark.parametrize("t0", [1.7e9, 12.5], ids=["unix-time", "relative-time"])
def test_write_frames_files_equal_python_can(tmp_path, t0):
    b = mixed_batch(4000, seed=1, t0=t0)  # ~310 kB of objects: three containers, objects straddling them
    path = tmp_path / "mixed.blf"
    write_frames(path, b)
    got = assert_equal_to_python_can(path)
    # what python-can's reader does to them: remote frames lose their payload, errors are never FD
    assert np.array_equal(got.flags, b.flags)
    assert np.all(got.dlc[(b.flags & FLAG_REMOTE) != 0] == 0)
    assert np.array_equal(got.channel, b.channel)


def test_uncompressed_and_small_containers_equal_python_can(tmp_path):
    import can

    b = mixed_batch(400, seed=2, t0=1.6e9)
    for level, size in ((0, 1000), (9, 333), (-1, 128 * 1024)):
        path = tmp_path / f"c{level}.blf"
        w = can.io.BLFWriter(str(path), compression_level=level, max_container_size=size)
        for i in range(len(b)):
            n = int(b.dlc[i])
            w.on_message_received(can.Message(
                timestamp=float(b.timestamp[i]), arbitration_id=int(b.arbitration_id[i]),
                is_extended_id=bool(b.flags[i] & FLAG_EXTENDED), is_fd=bool(b.is_fd[i]),
                is_error_frame=bool(b.flags[i] & FLAG_ERROR), is_remote_frame=bool(b.flags[i] & FLAG_REMOTE),
                error_state_indicator=bool(i % 3 == 0), dlc=n, data=bytes(b.data[i, :n]), channel=int(b.channel[i])))
        w.log_event("a global marker (an object type without a frame)", float(b.timestamp[10]))
        w.stop()
        assert_equal_to_python_can(path, batch_sizes=(3, 4096))


def test_sample_frames_recording_equals_python_can(tmp_path):
    """The recording layout the product reads: 64-byte FD sample frames of both bogies at 1 kHz."""
    n = 2500
    rng = np.random.default_rng(3)
    t = 1.7e9 + np.repeat(np.arange(n) * 1e-3, 2) + np.tile([0.0, 1e-4], n)
    b = FrameBatch(t, np.tile(np.array([0, 1], np.int16), n), np.tile(np.array([0x110, 0x120], np.uint32), n),
                   np.ones(2 * n, bool), np.full(2 * n, 64, np.uint8),
                   rng.integers(0, 256, (2 * n, 64), dtype=np.uint8), np.zeros(2 * n, np.uint8))
    path = tmp_path / "samples.blf"
    write_frames(path, b)
    got = assert_equal_to_python_can(path, batch_sizes=(512, 1024, 4096))
    assert np.array_equal(got.data, b.data)
    np.testing.assert_allclose(got.timestamp, b.timestamp, atol=1e-6)


# -- files built byte by byte --------------------------------------------------------------------------

FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
START = (2025, 3, 6, 1, 14, 12, 30, 456)  # SYSTEMTIME: year, month, weekday, day, h, m, s, ms


def file_header(file_size: int, start=START, header_size: int = 144) -> bytes:
    h = FILE_HEADER.pack(b"LOGG", header_size, 5, 0, 0, 0, 2, 6, 8, 1, file_size, 0, 0, 0, *start, *start)
    return h + bytes(header_size - len(h))


def obj(obj_type: int, body: bytes, ticks: int, flags: int = 2, version: int = 1, pad: int = 0) -> bytes:
    if version == 1:
        hdr = struct.pack("<LHHQ", flags, 0, 0, ticks)
    elif version == 2:
        hdr = struct.pack("<LBxHQ8x", flags, 0, 0, ticks)
    else:
        hdr = bytes(16)
    size = 16 + len(hdr) + len(body)
    return struct.pack("<4sHHLL", b"LOBJ", 16 + len(hdr), version, size, obj_type) + hdr + body + bytes(pad)


def container(payload: bytes, method: int = 2) -> bytes:
    data = zlib.compress(payload) if method == 2 else payload
    size = 32 + len(data)
    return (struct.pack("<4sHHLL", b"LOBJ", 16, 1, size, 10) + struct.pack("<H6xL4x", method, len(payload))
            + data + bytes(size % 4))


def blf_bytes(stream: bytes, cuts, methods=None, start=START) -> bytes:
    """A file holding ``stream`` in containers cut at ``cuts`` (byte offsets)."""
    edges = [0, *sorted(cuts), len(stream)]
    parts = []
    for i, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        parts.append(container(stream[a:b], methods[i] if methods else 2))
    body = b"".join(parts)
    return file_header(144 + len(body), start) + body


def random_objects(n: int, seed: int, big_ticks: bool = True) -> tuple[bytes, dict]:
    """``n`` random objects of every kind (python-can's layouts), with random padding between them."""
    rng = np.random.default_rng(seed)
    out = []
    kinds = {"can": 0, "can2": 0, "fd": 0, "fd64": 0, "err": 0, "marker": 0, "unknown": 0, "v3": 0, "short": 0}
    ticks = 0
    for i in range(n):
        kind = rng.choice(list(kinds))
        kinds[kind] += 1
        ticks += int(rng.integers(0, 10**7))
        t = ticks if not (big_ticks and rng.random() < 0.05) else int(rng.integers(2**53, 2**63))
        tflags = int(rng.choice([1, 2, 1, 2, 0, 3]))  # python-can: 10 us only for flags == 1
        version = 3 if kind == "v3" else int(rng.choice([1, 2]))
        ch = int(rng.integers(0, 6))
        can_id = int(rng.integers(0, 2**32))
        cflags = int(rng.integers(0, 256))
        data64 = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        if kind == "short":
            kind_of = rng.choice(["can", "fd", "fd64", "err"])
        else:
            kind_of = kind
        if kind_of in ("can", "can2", "v3"):
            body = struct.pack("<HBBL8s", ch, cflags, int(rng.integers(0, 16)), can_id, data64[:8])
            if kind_of == "can2":  # frame length, bit count, reserved
                body += rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
            typ = 86 if kind_of == "can2" else 1
        elif kind_of == "fd":
            fd_flags = int(rng.integers(0, 8))
            body = struct.pack("<HBBLLBBB5x64s", ch, cflags, int(rng.integers(0, 16)), can_id, 0, 0, fd_flags,
                               int(rng.choice([0, 3, 8, 12, 64, 70])), data64)
            typ = 100
        elif kind_of == "fd64":
            valid = int(rng.choice([0, 1, 8, 12, 20, 48, 64, 64]))
            have = valid if rng.random() < 0.7 else int(rng.integers(0, valid + 1))  # python-can issue 1905
            ext = 0 if rng.random() < 0.8 else 32 + 40 + have + int(rng.integers(-8, 8))
            fd_flags = int(rng.integers(0, 2**16)) & 0x7011 | (0x1000 if rng.random() < 0.8 else 0)
            body = struct.pack("<BBBBLLLLLLLHBBL", ch, int(rng.integers(0, 16)), valid, 0, can_id, 0, fd_flags,
                               0, 0, 0, 0, 0, int(rng.integers(0, 2)), ext, 0) + data64[:have]
            if ext:
                body += bytes(8)
            typ = 101
        elif kind_of == "err":
            body = struct.pack("<HHLBBBxLLH2x8s", ch, 0, 0, 0, 0, int(rng.choice([0, 3, 8, 12, 255])), 0, can_id, 0,
                               data64[:8])
            typ = 73
        elif kind_of == "marker":
            body = struct.pack("<LLL3xBLLL12x", 0, 0xFFFFFF, 0xFF3300, 0, 3, 2, 1) + b"abcdef"
            typ = 96
        else:
            body = rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8).tobytes().replace(b"LOBJ", b"LOBK")
            typ = int(rng.choice([2, 65, 115]))
        o = obj(typ, body, t, tflags, version, pad=int(rng.integers(0, 5)))
        if kind == "short":  # obj_size short of its header or struct: python-can reads on into the next object
            hdr = 16 + (8 if version == 2 else 0)  # (the channel inside: python-can's path fails on a bus > 32767)
            o = o[:16 + int(rng.integers(hdr + 2, hdr + len(body)))]
            o = o[:8] + struct.pack("<L", len(o)) + o[12:]
        out.append(o)
    # a last whole object, so that a short one before it never reads past the end of the file
    out.append(obj(100, struct.pack("<HBBLLBBB5x64s", 1, 0, 15, 0x110, 0, 0, 1, 64, bytes(64)), ticks, 2))
    kinds["fd"] += 1
    return b"".join(out), kinds


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_built_objects_equal_python_can(tmp_path, seed):
    stream, kinds = random_objects(600, seed)
    rng = np.random.default_rng(100 + seed)
    cuts = sorted(set(rng.integers(1, len(stream), 12).tolist()))  # objects and headers cut anywhere
    methods = [int(rng.choice([0, 2, 2])) for _ in range(len(cuts) + 1)]
    path = tmp_path / "built.blf"
    path.write_bytes(blf_bytes(stream, cuts, methods))
    got = assert_equal_to_python_can(path, batch_sizes=(1, 50, 4096))
    frames = kinds["can"] + kinds["can2"] + kinds["fd"] + kinds["fd64"] + kinds["err"] + kinds["short"]
    assert len(got) == frames
    r = blf.BlfReader(path)
    assert sum(len(b) for b in r.iter_batches(64)) == frames
    assert r.stats["skipped_objects"] == kinds["marker"] + kinds["unknown"]
    assert r.stats["bad_header_version"] == kinds["v3"]
    assert r.stats["big_ticks"] > 0


def test_timestamp_units_and_start_time(tmp_path):
    stream = (obj(1, struct.pack("<HBBL8s", 1, 0, 8, 0x123, bytes(8)), 150_000, flags=1)  # 1.5 s in 10 us
              + obj(1, struct.pack("<HBBL8s", 2, 0, 8, 0x123, bytes(8)), 2_500_000_001, flags=2)  # 2.5 s in ns
              + obj(1, struct.pack("<HBBL8s", 0, 0, 8, 0x123, bytes(8)), 3 * 10**9, flags=2, version=2))
    path = tmp_path / "units.blf"
    path.write_bytes(blf_bytes(stream, []))
    got = assert_equal_to_python_can(path, batch_sizes=(4096,))
    import datetime

    start = datetime.datetime(2025, 3, 1, 14, 12, 30, 456000, tzinfo=datetime.timezone.utc).timestamp()
    assert got.timestamp.tolist() == [start + 1.5, start + 2.500000001, start + 3.0]
    assert got.channel.tolist() == [0, 1, -1]


def test_unknown_compression_method_is_skipped_like_python_can(tmp_path):
    s1, _ = random_objects(50, 7, big_ticks=False)
    s2, _ = random_objects(50, 8, big_ticks=False)
    s3, _ = random_objects(50, 9, big_ticks=False)
    stream = s1 + s2 + s3
    path = tmp_path / "method.blf"
    path.write_bytes(blf_bytes(stream, [len(s1), len(s1) + len(s2)], methods=[2, 5, 0]))
    got = assert_equal_to_python_can(path, batch_sizes=(4096,))
    r = blf.BlfReader(path)
    assert sum(len(b) for b in r.iter_batches()) == len(got)
    assert r.unknown_compression == 1


# -- the kernel against its Python twin ----------------------------------------------------------------

def run_kernel(kernel, buf: np.ndarray, cap: int, chunk: int):
    """Feed ``buf`` in pieces of ``chunk`` bytes with output arrays of ``cap`` rows, like BlfReader."""
    rows, results = [], []
    stats = np.zeros(blf.N_STATS, np.int64)
    r = blf._Rows(cap)
    tail = np.zeros(0, np.uint8)
    for a in range(0, buf.shape[0], chunk):
        b = np.concatenate([tail, buf[a:a + chunk]])
        pos = 0
        while True:
            n, pos, status = kernel(b, pos, 1.6e9, r.n, r.ts, r.ticks, r.ten_us, r.channel, r.arb, r.is_fd, r.dlc,
                                    r.data, r.flags, stats)
            r.n = n
            results.append((int(n), int(pos), int(status)))
            if status == blf.ST_FULL:
                rows.append(r)
                r = blf._Rows(cap)
                continue
            break
        assert status == blf.ST_NEED_MORE
        tail = b[pos:]
    rows.append(r)
    cat = {k: np.concatenate([getattr(x, k)[:x.n] for x in rows]) for k in
           ("ts", "ticks", "ten_us", "channel", "arb", "is_fd", "dlc", "data", "flags")}
    return cat, results, stats


def test_kernel_matches_its_python_twin():
    stream, kinds = random_objects(150, 11)
    buf = np.frombuffer(stream, np.uint8)
    got, res_jit, st_jit = run_kernel(blf.parse_objects, buf, 16, 997)
    want, res_py, st_py = run_kernel(blf.parse_objects.py_func, buf, 16, 997)
    assert res_jit == res_py
    np.testing.assert_array_equal(st_jit, st_py)
    for k in got:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert got["ts"].size == sum(kinds[k] for k in ("can", "can2", "fd", "fd64", "err", "short"))


# -- broken files ----------------------------------------------------------------------------------------

@pytest.fixture
def recording(tmp_path) -> Path:
    path = tmp_path / "rec.blf"
    write_frames(path, mixed_batch(5000, seed=4, t0=1.7e9))  # four containers
    return path


def container_offsets(raw: bytes) -> list[tuple[int, int]]:
    out, pos = [], 144
    while pos < len(raw):
        size = struct.unpack_from("<L", raw, pos + 8)[0]
        out.append((pos, size))
        pos += size + size % 4
    return out


def test_truncated_file_gives_the_frames_before_then_input_error(tmp_path, recording):
    raw = recording.read_bytes()
    cons = container_offsets(raw)
    assert len(cons) >= 3
    assert assert_equal_to_python_can(recording, batch_sizes=(500,)) is not None
    (c1, s1), (c2, s2) = cons[1], cons[2]
    cuts = {"mid-container": c1 + s1 // 2, "in-object-header": c2 + 7, "container-header-only": c2 + 20,
            "at-a-container-boundary": c1,  # (an object goes on in the lost container)
            "one-byte-short": cons[-1][0] + cons[-1][1] - 1}  # (the last byte before the padding)
    # the header's file size is written when the logger stops: 144 (the header alone) if it never did
    unstopped = raw[:16] + struct.pack("<Q", 144) + raw[24:]
    for (name, cut), (stopped, data) in itertools.product(cuts.items(), [(True, raw), (False, unstopped)]):
        path = tmp_path / f"cut-{name}-{stopped}.blf"
        path.write_bytes(data[:cut])
        fast, ref, err_fast, err_ref = read_both(path, 500)
        assert err_fast is not None, name
        assert str(path) in str(err_fast) and "truncated" in str(err_fast), (name, err_fast)
        want = FrameBatch.concat(ref)  # python-can yields what it could decode, then stops silently
        assert_same(FrameBatch.concat(fast), want)
        assert 0 < len(want) < 5000 or name == "one-byte-short", name  # (only the zlib checksum lost)


def test_corrupt_container_gives_the_frames_before_then_input_error(tmp_path, recording):
    raw = bytearray(recording.read_bytes())
    (c1, s1) = container_offsets(bytes(raw))[1]
    raw[c1 + 40:c1 + 80] = b"\xff" * 40  # the zlib stream of the second container
    path = tmp_path / "corrupt.blf"
    path.write_bytes(bytes(raw))
    fast, ref, err_fast, err_ref = read_both(path, 100)
    assert err_fast is not None and err_ref is not None
    assert str(path) in str(err_fast) and "corrupt" in str(err_fast)
    assert_same(FrameBatch.concat(fast), FrameBatch.concat(ref))
    first = FrameBatch.concat(list(iter_frame_batches(recording, 100)))
    n = len(FrameBatch.concat(fast))
    assert 0 < n < len(first)
    assert_same(FrameBatch.concat(fast), first.take(slice(0, n)))


@pytest.mark.parametrize("where", ["outer", "inner"])
def test_bad_signature_gives_the_frames_before_then_input_error(tmp_path, where):
    s1, _ = random_objects(40, 5, big_ticks=False)
    s2, _ = random_objects(40, 6, big_ticks=False)
    if where == "inner":
        bad = s1 + b"LOBXLOBX" + s2  # (up to 4 bytes between objects are padding)
        path = tmp_path / "inner.blf"
        path.write_bytes(blf_bytes(bad, [len(s1) // 2]))
    else:
        raw = blf_bytes(s1 + s2, [len(s1)])
        second = container_offsets(raw)[1][0]
        path = tmp_path / "outer.blf"
        path.write_bytes(raw[:second] + b"JUNK" + raw[second + 4:])
    fast, ref, err_fast, err_ref = read_both(path, 7)
    assert err_fast is not None and err_ref is not None and str(path) in str(err_fast)
    assert_same(FrameBatch.concat(fast), FrameBatch.concat(ref))
    assert len(FrameBatch.concat(fast)) > 0


def test_not_blf_and_short_header(tmp_path):
    for name, content in (("empty.blf", b""), ("short.blf", b"LOGG" + bytes(30)), ("text.blf", b"x" * 500)):
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(InputError, match=name):
            list(iter_frame_batches(p))
    p = tmp_path / "header-only.blf"
    p.write_bytes(file_header(144))
    assert list(iter_frame_batches(p)) == []


def test_zero_size_object_and_huge_channel_are_errors_not_a_hang(tmp_path):
    good = obj(1, struct.pack("<HBBL8s", 1, 0, 8, 0x123, bytes(8)), 10)
    zero = struct.pack("<4sHHLL", b"LOBJ", 32, 1, 0, 1) + bytes(32)
    p = tmp_path / "zero.blf"
    p.write_bytes(blf_bytes(good + zero + good, []))
    got = []
    with pytest.raises(InputError, match="size 0"):
        for b in iter_frame_batches(p):
            got.append(b)
    assert len(FrameBatch.concat(got)) == 1
    p = tmp_path / "channel.blf"
    p.write_bytes(blf_bytes(good + obj(1, struct.pack("<HBBL8s", 40000, 0, 8, 0x123, bytes(8)), 20), []))
    with pytest.raises(InputError, match="bus number past 32767"):
        list(iter_frame_batches(p))


def test_fast_path_does_not_import_python_can(tmp_path, recording):
    code = ("import sys; from locomon_edge.frames import read_frames; b = read_frames(sys.argv[1]); "
            "print(len(b), 'can' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(recording)], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["5000", "False"]


def test_every_cut_between_two_containers_equals_python_can(tmp_path):
    """Every byte position of a split (mid header, mid struct, mid payload, in the padding)."""
    body_can = struct.pack("<HBBL8s", 2, 0, 5, 0x80000123, bytes(range(8)))
    body_fd = struct.pack("<HBBLLBBB5x64s", 1, 0, 13, 0x0FF, 0, 0, 0x3, 48, bytes(range(64)))
    body_fd64 = struct.pack("<BBBBLLLLLLLHBBL", 2, 9, 12, 0, 0x456, 0, 0x3000, 0, 0, 0, 0, 0, 0, 0, 0) + bytes(12)
    body_err = struct.pack("<HHLBBBxLLH2x8s", 1, 0, 0, 0, 0, 4, 0, 0x12, 0, b"errdata!")
    stream = b"".join([obj(1, body_can, 100, 1, 2, pad=2), obj(100, body_fd, 200, 2, 2), obj(96, bytes(30), 250),
                       obj(101, body_fd64, 300, 2, 1, pad=1), obj(73, body_err, 400, 1, 2),
                       obj(86, body_can + bytes(8), 500)])
    path = tmp_path / "cut.blf"
    for cut in range(1, len(stream)):
        path.write_bytes(blf_bytes(stream, [cut], methods=[0, 2]))
        fast, ref, err_fast, err_ref = read_both(path, 4096)
        assert err_fast is None and err_ref is None, cut
        assert_same(FrameBatch.concat(fast), FrameBatch.concat(ref))
        assert len(FrameBatch.concat(fast)) == 5, cut


def test_batches_larger_than_one_allocation_are_joined(tmp_path, monkeypatch):
    monkeypatch.setattr(blf, "_MAX_ROWS", 5)  # rows are allocated 5 at a time (64 Ki in use)
    path = tmp_path / "rec.blf"
    write_frames(path, mixed_batch(203, seed=9, t0=1.7e9))
    assert_equal_to_python_can(path, batch_sizes=(3, 5, 12, 4096))
