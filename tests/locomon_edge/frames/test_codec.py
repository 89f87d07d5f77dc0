"""locomon_edge.frames.codec: the CRC kernel against its references, encode against decode and cantools."""

import cantools
import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.frames.codec import RAW_NOT_AVAILABLE, Status, crc16_ccitt_rows, frame_crc
from locomon_edge.frames.dbc import load_codec
from tests.oracles.frames import crc16_ccitt, crc16_ccitt_rows_numpy


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def codec(cfg):
    return load_codec(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)


def test_crc16_known_check_value():
    # CRC-16/CCITT-FALSE check value for "123456789"
    assert crc16_ccitt(b"123456789") == 0x29B1
    rows = np.frombuffer(b"123456789" * 3, dtype=np.uint8).reshape(3, 9)
    assert list(crc16_ccitt_rows(rows)) == [0x29B1] * 3


def test_crc_kernel_equals_its_numpy_twin_and_the_bitwise_reference():
    rng = np.random.default_rng(7)
    rows = rng.integers(0, 256, size=(200, 64), dtype=np.uint8)
    assert np.array_equal(crc16_ccitt_rows(rows), crc16_ccitt_rows_numpy(rows))
    assert all(crc16_ccitt_rows(rows[i:i + 1])[0] == crc16_ccitt(bytes(rows[i])) for i in (0, 57, 199))
    for i in (0, 99, 199):
        assert frame_crc(rows, 0x120)[i] == crc16_ccitt(bytes(rows[i, :62]) + bytes([0x20, 0x01]))
    assert frame_crc(rows[:0], 0x110).shape == (0,)


def test_round_trip_within_one_quantisation_step_and_matches_cantools(cfg, codec):
    rng = np.random.default_rng(1)
    db = cantools.database.load_file(str(cfg.can.dbc_path))
    for bogie in ("A", "B"):
        lay = codec.layouts[bogie]
        vals = rng.normal(0, 5, size=(50, lay.n_channels))  # well inside +-4 g
        frames = codec.encode(bogie, np.arange(50) + 65500, np.zeros(50), vals)
        dec = codec.decode(lay.frame_id, frames)
        assert dec.crc_ok.all()
        assert np.all(np.abs(dec.values - vals) <= lay.scale / 2 + 1e-12)
        assert list(dec.counter[:37:36]) == [65500, 0]
        msg = db.get_message_by_name(lay.name)
        for i in (0, 17, 49):
            ref = msg.decode(bytes(frames[i]))
            for j, name in enumerate(lay.channel_names):
                assert ref[name.replace(".", "_")] == pytest.approx(dec.values[i, j], abs=1e-9)
            assert ref["counter"] == dec.counter[i]


def test_clipping_sets_saturated_and_missing_is_nan(codec):
    lay = codec.layouts["A"]
    vals = np.zeros((3, lay.n_channels))
    vals[1, 0] = 1e4  # far beyond +-16 g
    vals[2, 5] = np.nan
    frames = codec.encode("A", np.arange(3), np.zeros(3), vals)
    dec = codec.decode(lay.frame_id, frames)
    assert dec.status[1] & Status.CHANNEL_SATURATED and not dec.status[0] & Status.CHANNEL_SATURATED
    assert dec.values[1, 0] == pytest.approx(lay.scale[0] * 32767)
    assert np.isnan(dec.values[2, 5]) and frames[2, 3 + 10 : 3 + 12].view("<i2")[0] == RAW_NOT_AVAILABLE


def test_corruption_and_wrong_data_id_fail_crc(codec):
    lay_a, lay_b = codec.layouts["A"], codec.layouts["B"]
    frames = codec.encode("A", np.arange(4), np.zeros(4), np.ones((4, lay_a.n_channels)))
    frames[1, 10] ^= 0x01
    dec = codec.decode(lay_a.frame_id, frames)
    assert list(dec.crc_ok) == [True, False, True, True]
    # an A frame presented under B's id fails: the data id is in the CRC
    assert not codec.decode(lay_b.frame_id, frames).crc_ok.any()
