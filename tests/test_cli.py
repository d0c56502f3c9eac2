"""The ``coffee`` console command: each subcommand is its module's own command line."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from coffee.cli import COMMANDS, main


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_names_a_runnable_module(name):
    module = COMMANDS[name][0]
    spec = importlib.util.find_spec(module)
    assert spec is not None, module
    # A package runs its __main__; a module must have a main guard.
    if spec.submodule_search_locations:
        assert importlib.util.find_spec(f"{module}.__main__") is not None, module
    else:
        assert 'if __name__ == "__main__":' in Path(spec.origin).read_text(), module


def test_a_subcommand_gets_its_arguments(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["pose", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "--K FX FY CX CY" in out and "--sequence" in out


def test_unknown_subcommand_says_so_and_lists_them(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["trian"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "unknown subcommand 'trian'" in err and "train" in err and "bench" in err
    main([])
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_the_installed_command_passes_hydra_overrides():
    exe = shutil.which("coffee")
    cmd = [exe] if exe else [sys.executable, "-m", "coffee.cli"]
    out = subprocess.run(
        [*cmd, "train", "--cfg", "job", "+experiment=quickstart", "trainer.max_epochs=3"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "max_epochs: 3" in out.stdout
