"""locomon_edge.frames.dbc: DBC problems are config errors; the compile cache equals cantools'
compilation and spares its import."""

import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.errors import ConfigError
from locomon_edge.frames.codec import FrameCodec
from locomon_edge.frames.dbc import compile_dbc, load_codec


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_broken_dbc_is_a_config_error(cfg, tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text(cfg.can.dbc_path.read_text().replace(" SG_ A_axlebox_1L_z", " SG_ A_axlebox_1L_q"))
    with pytest.raises(ConfigError, match="lacks signal A_axlebox_1L_z"):
        load_codec(bad, cfg.vehicle, cfg.can.messages)
    bad.write_text("BO_ nonsense")
    with pytest.raises(ConfigError, match="cannot load DBC"):
        load_codec(bad, cfg.vehicle, cfg.can.messages)


def _same_layouts(a: FrameCodec, b: FrameCodec) -> None:
    assert set(a.layouts) == set(b.layouts)
    for k, x in a.layouts.items():
        y = b.layouts[k]
        assert (x.bogie, x.name, x.frame_id, x.data_id, x.channel_names) == (y.bogie, y.name, y.frame_id, y.data_id,
                                                                             y.channel_names)
        np.testing.assert_array_equal(x.scale, y.scale)


def test_compiled_dbc_cache_equals_cantools_and_spares_its_import(cfg, tmp_path, monkeypatch):
    """The second load_codec of the same DBC reads the cache (a process with cantools made
    unimportable still gets the codec), equal to the cantools compilation; an edited DBC or another
    message name is compiled afresh; a corrupt cache file is ignored."""
    import subprocess
    import sys

    monkeypatch.setenv("LOCOMON_CACHE_DIR", str(tmp_path / "cache"))
    dbc = tmp_path / "s.dbc"
    dbc.write_text(cfg.can.dbc_path.read_text())
    direct = compile_dbc(dbc, cfg.vehicle, cfg.can.messages)
    first = load_codec(dbc, cfg.vehicle, cfg.can.messages)
    files = list((tmp_path / "cache").glob("dbc-*.json"))
    assert len(files) == 1
    _same_layouts(direct, first)
    code = ("import sys; sys.modules['cantools'] = None\n"
            "from locomon_edge.config import load_config\nfrom locomon_edge.frames import load_codec\n"
            "cfg = load_config()\n"
            f"c = load_codec({str(dbc)!r}, cfg.vehicle, cfg.can.messages)\n"
            "print(repr([float(x) for x in c.layouts['A'].scale]))\n")
    env = {**__import__("os").environ, "LOCOMON_CACHE_DIR": str(tmp_path / "cache")}
    root = __import__("pathlib").Path(__file__).resolve().parents[3]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    assert eval(out.stdout.strip()) == [float(x) for x in direct.layouts["A"].scale]

    # an edited DBC (another scale on one signal) is not served from the old entry
    text = dbc.read_text()
    line = next(ln for ln in text.splitlines() if " SG_ A_axlebox_1L_z " in ln)
    dbc.write_text(text.replace(line, line.replace("(0.0047885494552446055,0)", "(0.005,0)")))
    edited = load_codec(dbc, cfg.vehicle, cfg.can.messages)
    assert edited.layouts["A"].scale[0] == 0.005 != first.layouts["A"].scale[0]
    assert len(list((tmp_path / "cache").glob("dbc-*.json"))) == 2
    # a broken DBC is still an error (failures are never cached)
    dbc.write_text(text.replace(" SG_ A_axlebox_1L_z", " SG_ A_axlebox_1L_q"))
    with pytest.raises(ConfigError, match="lacks signal"):
        load_codec(dbc, cfg.vehicle, cfg.can.messages)
    # a corrupt entry is compiled again
    dbc.write_text(text)
    files[0].write_text("{not json")
    _same_layouts(direct, load_codec(dbc, cfg.vehicle, cfg.can.messages))
