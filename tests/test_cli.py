import subprocess
import sys

import lgssm_ppl
from lgssm_ppl.cli import main


def test_version(capsys):
    try:
        main(["--version"])
    except SystemExit as e:
        assert e.code == 0
    out = capsys.readouterr().out
    assert lgssm_ppl.__version__ in out and "fused C kernels: built" in out
    from lgssm_ppl import native

    with native.disabled():
        try:
            main(["--version"])
        except SystemExit as e:
            assert e.code == 0
    assert "fused C kernels: unavailable (turned off by" in capsys.readouterr().out


def test_help_lists_commands():
    out = subprocess.run(
        [sys.executable, "-m", "lgssm_ppl", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "usage: lgssm" in out


def test_public_names_resolve_and_do_not_shadow_submodules():
    import importlib
    import pkgutil

    submodules = {m.name for m in pkgutil.iter_modules(lgssm_ppl.__path__)}
    for name, target in lgssm_ppl._EXPORTS.items():
        assert name not in submodules, f"export {name!r} would be replaced by the submodule"
        module, _, attr = target.partition(":")
        assert getattr(lgssm_ppl, name) is getattr(importlib.import_module(module), attr or name)
    assert lgssm_ppl.kalman.filter is importlib.import_module("lgssm_ppl.kalman").filter


_TORCH_FREE = """
import sys
{}
heavy = sorted(m for m in ("torch", "pyro", "mujoco", "cvxpy") if m in sys.modules)
print(",".join(heavy) or "none")
"""


def test_help_and_the_cli_module_import_no_torch():
    # `lgssm --help` answers at once: every command defers torch, Pyro and MuJoCo to its run
    for code in ("import lgssm_ppl.cli",
                 "from lgssm_ppl.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass"):
        out = subprocess.run([sys.executable, "-c", _TORCH_FREE.format(code)], capture_output=True,
                             text=True, check=True).stdout
        assert out.splitlines()[-1] == "none", out
