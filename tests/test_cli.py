"""Every CLI command exists, has --help with examples, and the console scripts are declared."""

import subprocess
import sys
import tomllib
from importlib import import_module
from pathlib import Path

import pytest

from thickgen import cli as thickgen_cli
from train_geometry import cli as train_cli

ROOT = Path(__file__).resolve().parents[1]

ALL = [(thickgen_cli.main, "thickgen", name, mod) for name, mod in thickgen_cli.COMMANDS.items()]
ALL += [(train_cli.main, "train-geometry", name, mod) for name, mod in train_cli.COMMANDS.items()]


@pytest.mark.parametrize("main,prog,name,modname", ALL, ids=[f"{a[1]}-{a[2]}" for a in ALL])
def test_command_has_help_with_examples(main, prog, name, modname, capsys):
    mod = import_module(modname)  # every registered command must exist
    assert mod.HELP.strip() and mod.EXAMPLES.strip()
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out
    assert f"{prog} {name}" in out  # examples show the real invocation


def test_console_scripts_declared():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    scripts = meta["project"]["scripts"]
    assert scripts["thickgen"] == "thickgen.cli:main"
    assert scripts["train-geometry"] == "train_geometry.cli:main"


def test_no_command_prints_usage_and_fails():
    proc = subprocess.run([sys.executable, "-m", "thickgen.cli"], capture_output=True, text=True,
                          cwd=ROOT)
    assert proc.returncode == 2
    assert "COMMAND" in proc.stdout
