import cantools
import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.errors import ConfigError
from locomon_edge.frames import (
    RAW_NOT_AVAILABLE,
    FrameCodec,
    Status,
    crc16_ccitt,
    crc16_ccitt_rows,
    crc16_ccitt_rows_py,
    frame_crc,
)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def codec(cfg):
    return FrameCodec.from_dbc(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)


def test_crc16_known_check_value():
    # CRC-16/CCITT-FALSE check value for "123456789"
    assert crc16_ccitt(b"123456789") == 0x29B1
    rows = np.frombuffer(b"123456789" * 3, dtype=np.uint8).reshape(3, 9)
    assert list(crc16_ccitt_rows(rows)) == [0x29B1] * 3


def test_crc_kernel_equals_its_numpy_twin_and_the_bytewise_reference():
    rng = np.random.default_rng(7)
    rows = rng.integers(0, 256, size=(200, 64), dtype=np.uint8)
    assert np.array_equal(crc16_ccitt_rows(rows), crc16_ccitt_rows_py(rows))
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


def test_broken_dbc_is_a_config_error(cfg, tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text(cfg.can.dbc_path.read_text().replace(" SG_ A_axlebox_1L_z", " SG_ A_axlebox_1L_q"))
    with pytest.raises(ConfigError, match="lacks signal A_axlebox_1L_z"):
        FrameCodec.from_dbc(bad, cfg.vehicle, cfg.can.messages)
    bad.write_text("BO_ nonsense")
    with pytest.raises(ConfigError, match="cannot load DBC"):
        FrameCodec.from_dbc(bad, cfg.vehicle, cfg.can.messages)


def _same_layouts(a: FrameCodec, b: FrameCodec) -> None:
    assert set(a.layouts) == set(b.layouts)
    for k, x in a.layouts.items():
        y = b.layouts[k]
        assert (x.bogie, x.name, x.frame_id, x.data_id, x.channel_names) == (y.bogie, y.name, y.frame_id, y.data_id,
                                                                             y.channel_names)
        np.testing.assert_array_equal(x.scale, y.scale)


def test_compiled_dbc_cache_equals_cantools_and_spares_its_import(cfg, tmp_path, monkeypatch):
    """The second from_dbc of the same DBC reads the cache (a process with cantools made
    unimportable still gets the codec), equal to the cantools compilation; an edited DBC or another
    message name is compiled afresh; a corrupt cache file is ignored."""
    import subprocess
    import sys

    monkeypatch.setenv("LOCOMON_CACHE_DIR", str(tmp_path / "cache"))
    dbc = tmp_path / "s.dbc"
    dbc.write_text(cfg.can.dbc_path.read_text())
    direct = FrameCodec._compile_dbc(dbc, cfg.vehicle, cfg.can.messages)
    first = FrameCodec.from_dbc(dbc, cfg.vehicle, cfg.can.messages)
    files = list((tmp_path / "cache").glob("dbc-*.json"))
    assert len(files) == 1
    _same_layouts(direct, first)
    code = ("import sys; sys.modules['cantools'] = None\n"
            "from locomon_edge.config import load_config\nfrom locomon_edge.frames import FrameCodec\n"
            "cfg = load_config()\n"
            f"c = FrameCodec.from_dbc({str(dbc)!r}, cfg.vehicle, cfg.can.messages)\n"
            "print(repr([float(x) for x in c.layouts['A'].scale]))\n")
    env = {**__import__("os").environ, "LOCOMON_CACHE_DIR": str(tmp_path / "cache")}
    root = __import__("pathlib").Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    assert eval(out.stdout.strip()) == [float(x) for x in direct.layouts["A"].scale]

    # an edited DBC (another scale on one signal) is not served from the old entry
    text = dbc.read_text()
    line = next(ln for ln in text.splitlines() if " SG_ A_axlebox_1L_z " in ln)
    dbc.write_text(text.replace(line, line.replace("(0.0047885494552446055,0)", "(0.005,0)")))
    edited = FrameCodec.from_dbc(dbc, cfg.vehicle, cfg.can.messages)
    assert edited.layouts["A"].scale[0] == 0.005 != first.layouts["A"].scale[0]
    assert len(list((tmp_path / "cache").glob("dbc-*.json"))) == 2
    # a broken DBC is still an error (failures are never cached)
    dbc.write_text(text.replace(" SG_ A_axlebox_1L_z", " SG_ A_axlebox_1L_q"))
    with pytest.raises(ConfigError, match="lacks signal"):
        FrameCodec.from_dbc(dbc, cfg.vehicle, cfg.can.messages)
    # a corrupt entry is compiled again
    dbc.write_text(text)
    files[0].write_text("{not json")
    _same_layouts(direct, FrameCodec.from_dbc(dbc, cfg.vehicle, cfg.can.messages))
