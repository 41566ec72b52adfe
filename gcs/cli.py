"""`gcs` command line: one sub-command per module named in :data:`COMMANDS` (in :mod:`gcs.commands`;
``commands/connect.py`` is no command, it holds the vehicle options ``fly`` and ``upload`` share).

Each command module exposes ``HELP: str``, ``add_arguments(parser)`` and
``run(args) -> int``. Exit codes: 0 success, 1 a result that violates a
requirement (the command says which), 2 bad input or a failure to run.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

COMMANDS: tuple[str, ...] = ("plan", "check", "sim", "fly", "upload", "export", "view", "report")


def _available() -> dict[str, object]:
    modules: dict[str, object] = {}
    for name in COMMANDS:
        try:
            modules[name] = importlib.import_module(f"gcs.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"gcs.commands.{name}":
                raise
    return modules


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available sub-command."""
    parser = argparse.ArgumentParser(
        prog="gcs", description="MAVLink ground station planning STL fleet missions."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module in _available().items():
        p = sub.add_parser(name, help=getattr(module, "HELP", ""), description=getattr(module, "HELP", ""))
        module.add_arguments(p)  # type: ignore[attr-defined]
        p.set_defaults(_run=module.run)  # type: ignore[attr-defined]
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gcs`` console script."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv:
        # A command may rewrite its own arguments first (fly: `--wind -2,0,0`, a value with a minus sign).
        prepare = getattr(_available().get(argv[0]), "prepare_argv", None)
        if prepare is not None:
            argv = [argv[0], *prepare(argv[1:])]
    args = parser.parse_args(argv)
    try:
        code = int(args._run(args))
    except KeyboardInterrupt:
        print("gcs: interrupted", file=sys.stderr)
        code = 130
    except BrokenPipeError:  # `gcs report ... | head`: the reader left; no traceback at exit either
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 141  # 128 + SIGPIPE, as a shell reports it; 1 would read as "violated"
    return code


if __name__ == "__main__":
    sys.exit(main())
