"""The console scripts of pyproject.toml: each names a callable, and the cab's and the depot's are
the ``locomon-edge cab`` / ``locomon-edge depot`` subcommands under their own names."""

import importlib
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def scripts() -> dict[str, str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def test_every_console_script_names_a_callable():
    assert {"locomon-edge", "locomon-cab", "locomon-depot"} <= set(scripts())
    for name, target in scripts().items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), name


@pytest.mark.parametrize("func, argv, prog", [("cab_main", ["--help"], "locomon-edge cab"),
                                              ("depot_main", ["collect", "--help"], "locomon-edge depot collect")])
def test_cab_and_depot_scripts_are_the_subcommands(func, argv, prog, capsys):
    from locomon_edge import cli

    with pytest.raises(SystemExit) as e:
        getattr(cli, func)(argv)
    assert e.value.code == 0
    assert prog in capsys.readouterr().out
