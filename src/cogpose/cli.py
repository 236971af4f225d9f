"""``cogpose`` command line.

Each subcommand lives in its own module ``cogpose.commands.<name>`` exposing

* ``HELP: str`` - one-line description,
* ``add_arguments(parser: argparse.ArgumentParser) -> None``,
* ``run(args: argparse.Namespace) -> int`` - the exit code.

Modules are imported lazily so ``cogpose --help`` stays fast. User errors (:class:`CogposeError`) are
printed as one line ``cogpose <cmd>: error: ...`` with a non-zero exit code; ``--debug`` re-raises them
with the full traceback.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from typing import Sequence

from cogpose import __version__
from cogpose.errors import CogposeError

#: subcommand -> module; a module that does not exist (yet) is simply not offered.
COMMANDS: dict[str, str] = {
    "demo": "cogpose.commands.demo",
    "estimate": "cogpose.commands.estimate",
    "track": "cogpose.commands.track",
    "info": "cogpose.commands.info",
    "selfcheck": "cogpose.commands.selfcheck",
    "export-view": "cogpose.commands.export_view",
    "make-pairs": "cogpose.commands.make_pairs",
    "synth": "cogpose.commands.synth",
    "cache-views": "cogpose.commands.cache_views",
    "train": "cogpose.commands.train",
    "adapt": "cogpose.commands.adapt",
    "plot-training": "cogpose.commands.plot_training",
    "eval": "cogpose.commands.eval",
    "score": "cogpose.commands.score",
    "bench": "cogpose.commands.bench",
    "analyze": "cogpose.commands.analyze",
    "segment": "cogpose.commands.segment",
    "detect": "cogpose.commands.detect",
}


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None
        raise


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(
        prog="cogpose",
        description="Single-reference novel-object 6DoF pose estimation from RGB-D (COG).",
    )
    parser.add_argument("--version", action="version", version=f"cogpose {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.command_parsers = {}  # command name -> its parser (flag_message)
    modules = {}
    for name, modname in COMMANDS.items():
        mod = _load(modname)
        if mod is None:
            continue
        p = sub.add_parser(name, help=getattr(mod, "HELP", ""), description=getattr(mod, "HELP", ""))
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show full tracebacks")
        mod.add_arguments(p)
        modules[name] = mod
        parser.command_parsers[name] = p
    return parser, modules


def flag_message(message: str, parser: argparse.ArgumentParser) -> str:
    """A library error names its parameter first (``dataset /x: not a directory``); on the command line the same
    message names the command's flag for it (``--dataset /x: ...``) when the command has that flag."""
    head = re.match(r"([a-z][a-z0-9_]*)(?=[ :])", message)
    if head:
        flag = "--" + head.group(1).replace("_", "-")
        if flag in parser._option_string_actions:
            return flag + message[head.end():]
    return message


def main(argv: Sequence[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 1
    try:
        return int(modules[args.command].run(args) or 0)
    except CogposeError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"cogpose {args.command}: error: {flag_message(str(exc), parser.command_parsers[args.command])}",
              file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"cogpose {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
