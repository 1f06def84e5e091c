"""The command-line programs: their names, their parsers, and the ``--version`` they share.

``PROGRAMS`` is the one list of commands (pyproject's console scripts must match it; a test
checks). Each entry names the function that builds that program's argparse parser, so shell
completions (:mod:`movexd.completion`) are generated from the parsers themselves and cannot
drift.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

from . import __version__

__all__ = ["PROGRAMS", "add_version", "version_text", "parser_for"]


def version_text(prog: str) -> str:
    return f"{prog} {__version__}"


def add_version(parser: argparse.ArgumentParser, prog: str | None = None) -> None:
    """``--version``: print "PROG VERSION" and exit 0."""
    parser.add_argument("--version", action="version",
                        version=version_text(prog or parser.prog.split()[0]),
                        help="print the version and exit")


# command -> (module, function building its parser): imported only when asked for, so that
# `python -m movexd.completion commands` needs nothing but the standard library.
PROGRAMS: dict[str, tuple[str, str]] = {
    "movexd": ("movexd.cli", "completion_parser"),  # the daemon's options and check-config
    "movexctl": ("movexd.ctl", "build_parser"),
    "movex-sim": ("movexd.simcli", "completion_parser"),
    "movex-mip": ("movexd.tools.mip", "build_parser"),
    "movex-fit": ("movexd.tools.fit.cli", "_parser"),
    "movex-log": ("movexd.tools.log", "_parser"),
    "movex-live": ("movexd.tools.live", "build_parser"),
}


def parser_for(prog: str) -> argparse.ArgumentParser:
    module, function = PROGRAMS[prog]
    build: Callable[[], argparse.ArgumentParser] = getattr(importlib.import_module(module),
                                                           function)
    return build()
