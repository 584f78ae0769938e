import subprocess
import sys

import lgssm_ppl
from lgssm_ppl.cli import main


def test_version(capsys):
    try:
        main(["--version"])
    except SystemExit as e:
        assert e.code == 0
    assert lgssm_ppl.__version__ in capsys.readouterr().out


def test_help_lists_commands():
    out = subprocess.run(
        [sys.executable, "-m", "lgssm_ppl", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "usage: lgssm" in out
