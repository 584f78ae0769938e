"""The ``lgssm`` command line.

Each subcommand has its own module in this package; it defines ``add_cli(subparsers)``, which
adds its parser and sets ``func`` to the function run with the parsed arguments. A command
module imports only torch-free modules at module level and defers the work that needs torch,
Pyro or MuJoCo to its run function, so that ``lgssm --help`` answers at once
(docs/architecture.md).
"""
from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

# Before torch is imported by any subcommand: idle OpenMP threads that spin starve the other
# core on small shared machines. (MUJOCO_GL is set where MuJoCo is imported: lgssm_ppl.tasks.)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from lgssm_ppl import __version__
from lgssm_ppl.plugins import UnknownPluginError

# Modules contributing subcommands, in the order `lgssm --help` lists them.
COMMAND_MODULES = (
    "lgssm_ppl.cli.demo",
    "lgssm_ppl.cli.collect",
    "lgssm_ppl.cli.inspect",
    "lgssm_ppl.cli.train",
    "lgssm_ppl.cli.calibrate",
    "lgssm_ppl.cli.export",
    "lgssm_ppl.cli.card",
    "lgssm_ppl.cli.control",
    "lgssm_ppl.cli.replay",
    "lgssm_ppl.cli.evaluate",
    "lgssm_ppl.cli.report",
    "lgssm_ppl.cli.import_bag",
    "lgssm_ppl.cli.export_ros2",
)


class OverridesParser(argparse.ArgumentParser):
    """argparse stops collecting positionals at the first option; this parser also takes the
    ``key=value`` overrides that follow the options (``lgssm train smoke --out X train.lr=1e-3``)."""

    def parse_known_args(self, args=None, namespace=None):
        ns, extras = super().parse_known_args(args, namespace)
        overrides = [a for a in extras if "=" in a and not a.startswith("-")]
        ns.overrides = [*getattr(ns, "overrides", []), *overrides]
        return ns, [a for a in extras if a not in overrides]


def parse_options(items: list[str]) -> dict:
    """``--option KEY=VALUE`` items (``lgssm collect``, ``lgssm control``) as a dict; a value
    parses as an int, else a float, else stays text."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--option expects KEY=VALUE, got {item!r}")
        try:
            options[key] = int(value)
        except ValueError:
            try:
                options[key] = float(value)
            except ValueError:
                options[key] = value
    return options


class _Version(argparse.Action):
    """``--version``: the package, torch, whether the fused C kernels are built and the conv
    nets' precision for ``model.conv_bf16=auto`` (computed only when asked, since it may
    compile the kernels and probe the convolutions)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the versions and the fused kernels' status, then exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        # deferred: only --version needs torch (and the nets whose precision it reports)
        import torch

        from lgssm_ppl import native, precision
        from lgssm_ppl.networks import probe_nets

        kernels = ("built" if native.library() is not None
                   else f"unavailable ({native.unavailable_reason()}): torch paths only")
        print(f"lgssm-ppl {__version__}\ntorch {torch.__version__}\nfused C kernels: {kernels}")
        # model.conv_bf16=auto: measured on this CPU at first use (seconds), then cached
        print(precision.describe(precision.conv_choice("auto", probe_nets)))
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lgssm",
        description="Robust generative latent dynamics from images: collect, train, control, replay.",
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        importlib.import_module(module).add_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        result = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, UnknownPluginError) as err:
        # User-facing errors: one clear line, no traceback from deep inside torch.
        if os.environ.get("LGSSM_TRACEBACK"):
            raise
        message = os_error_message(err) if isinstance(err, OSError) else str(err)
        print(f"lgssm {args.command}: error: {message}", file=sys.stderr)
        print("(set LGSSM_TRACEBACK=1 for the full traceback)", file=sys.stderr)
        return 2
    return int(result or 0)


# What each filesystem fault means for the user, and what to do about it.
_OS_HINTS = {
    errno.EISDIR: "is a directory, expected a file; name a file",
    errno.ENOTDIR: "a part of this path is a file, expected a directory; choose another path",
    errno.EEXIST: "already exists; remove it or choose another path",
    errno.EROFS: "is on a read-only file system; choose a writable location",
    errno.EACCES: "permission denied; choose a location you may write to (or fix its permissions)",
    errno.EPERM: "operation not permitted; choose another location",
    errno.ENOSPC: "no space left on the device; free some space or choose another location",
    errno.EDQUOT: "disk quota exceeded; free some space or choose another location",
    errno.ENOENT: "does not exist; check the path",
    errno.ENAMETOOLONG: "the name is too long; choose a shorter path",
}


def os_error_message(err: OSError) -> str:
    """One line for an ``OSError``: the path, the problem and the fix. An error raised with
    its own message (``FileNotFoundError("no episodes in ...")``) keeps it."""
    if err.strerror is None:
        return str(err)
    hint = _OS_HINTS.get(err.errno, err.strerror[:1].lower() + err.strerror[1:])
    if err.errno == errno.EEXIST and err.filename is not None and os.path.isfile(err.filename):
        hint = "is a file, expected a directory; choose another path"
    paths = [p for p in (err.filename, err.filename2) if p is not None]
    where = " -> ".join(repr(os.fsdecode(p)) for p in paths)
    return f"{where}: {hint}" if where else f"{hint} ({err.strerror})"

