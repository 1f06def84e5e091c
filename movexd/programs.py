"""The command-line programs: their names, their parsers, and the ``--version`` they share.

``PROGRAMS`` is the one list of commands (pyproject's console scripts must match it; a test
checks). Each entry builds that program's argparse parser on demand, so shell completions
(:mod:`movexd.completion`) are generated from the parsers themselves and cannot drift.
"""

from __future__ import annotations

import argparse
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


def _movexd() -> argparse.ArgumentParser:
    from .cli import completion_parser
    return completion_parser()


def _movexctl() -> argparse.ArgumentParser:
    from .ctl import build_parser
    return build_parser()


def _movex_sim() -> argparse.ArgumentParser:
    from .simcli import completion_parser
    return completion_parser()


def _movex_mip() -> argparse.ArgumentParser:
    from .tools.mip import build_parser
    return build_parser()


def _movex_fit() -> argparse.ArgumentParser:
    from .tools.fit.cli import _parser
    return _parser()


def _movex_log() -> argparse.ArgumentParser:
    from .tools.log import _parser
    return _parser()


PROGRAMS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "movexd": _movexd,
    "movexctl": _movexctl,
    "movex-sim": _movex_sim,
    "movex-mip": _movex_mip,
    "movex-fit": _movex_fit,
    "movex-log": _movex_log,
}


def parser_for(prog: str) -> argparse.ArgumentParser:
    return PROGRAMS[prog]()
