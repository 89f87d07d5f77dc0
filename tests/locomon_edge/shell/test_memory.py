"""Raw-window writing without whole copies: the same .npy bytes as np.save, read back by np.load."""

import io
import tracemalloc

import numpy as np
import pytest

from locomon_edge.shell.outbox import npz_bytes, write_npy


def _arrays():
    rng = np.random.default_rng(3)
    c = rng.integers(-32768, 32767, size=(3000, 54), dtype=np.int16)
    return {
        "counts": c,
        "fortran": np.asfortranarray(rng.standard_normal((7, 5))),
        "strided": c[::3, 1::2],
        "sample_index": np.arange(10, 3010, dtype=np.int64),
        "scalar": np.array(2.5),
        "empty": np.zeros((0, 4), np.int16),
    }


@pytest.mark.parametrize("name", list(_arrays()))
def test_write_npy_gives_the_bytes_of_np_save(name):
    a = _arrays()[name]
    ours, ref = io.BytesIO(), io.BytesIO()
    write_npy(ours, a)
    np.save(ref, a, allow_pickle=False)
    assert ours.getvalue() == ref.getvalue()


def test_npz_of_a_raw_window_reads_back_exactly():
    arrays = _arrays()
    blob = npz_bytes(arrays)
    with np.load(io.BytesIO(bytes(blob))) as z:
        assert sorted(z.files) == sorted(arrays)
        for k, a in arrays.items():
            assert z[k].dtype == a.dtype and z[k].shape == a.shape
            assert np.array_equal(z[k], a)


def test_object_arrays_are_refused():
    with pytest.raises(ValueError, match="object"):
        write_npy(io.BytesIO(), np.array([None, 1], dtype=object))


def test_no_whole_copy_of_the_window_is_made():
    counts = np.zeros((30000, 54), np.int16)  # 3.24 MB, as a 30-s raw window
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        blob = npz_bytes({"counts": counts})
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    # the stored archive itself (~counts.nbytes, it is ZIP_STORED) and slices; a copy would double it
    assert len(blob) >= counts.nbytes
    assert peak < 1.5 * counts.nbytes, peak


def _rss_kib():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/smaps"), reason="Linux only")
def test_llvm_code_pages_leave_rss_and_kernels_still_work():
    from numba import njit

    from locomon_edge.estimation import RecursiveLeastSquares
    from locomon_edge.shell.process import drop_clean_library_pages

    rng = np.random.default_rng(0)
    X, Y = rng.standard_normal((50, 4)), rng.standard_normal(50)
    est = RecursiveLeastSquares(4)
    est.update(X, Y)
    before_theta = np.array(est.theta)
    rss0 = _rss_kib()
    n = drop_clean_library_pages()
    rss1 = _rss_kib()
    assert n > 10 * 2**20  # resident bytes dropped: LLVM's code is tens of MiB
    assert rss1 < rss0 - 10 * 1024, (rss0, rss1)  # LLVM's code is tens of MiB
    # a loaded kernel runs, and a fresh compile (LLVM's code read back on use) works
    est2 = RecursiveLeastSquares(4)
    est2.update(X, Y)
    assert np.array_equal(est2.theta, before_theta)

    @njit
    def twice(a):
        return 2.0 * a.sum()

    assert twice(np.ones(3)) == 6.0
    assert drop_clean_library_pages("no-such-library-name") == 0
