"""bash and zsh completion for every movexd command, generated from the argparse parsers.

    python -m movexd.completion bash|zsh      (also: movexctl completion bash|zsh)
    python -m movexd.completion commands      the command names, one a line (for install.sh)

The parsers are walked into a tree of :class:`Node` (subcommands, options, which options take
a value, value choices, file arguments); each shell gets that tree as two lookup functions and
one small driver that follows the words typed so far down the tree. ``make install`` writes
the bash script once per command name (bash-completion loads by name) and the zsh one as
``_movex`` in site-functions.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .programs import PROGRAMS, parser_for

__all__ = ["Node", "describe", "tree", "bash_script", "zsh_script", "main"]

FILES = "@files"  # the value marker both shells read as "complete file names"
_FILE_WORDS = ("FILE", "PATH", "DIR", "OUT", "PNG", "SOCKET", "PORT", "CONTROLLER", "CSV",
               "PARQUET", "CONFIG")


@dataclass
class Option:
    flags: tuple[str, ...]
    help: str
    takes_value: bool
    values: str = ""  # space-separated choices, FILES, or "" (free text)


@dataclass
class Node:
    """One parser: its options, positional values, and subcommands."""

    help: str = ""
    options: list[Option] = field(default_factory=list)
    positional: str = ""  # choices of the positionals, FILES, or ""
    subcommands: dict[str, Node] = field(default_factory=dict)


def _values(action: argparse.Action) -> str:
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        return " ".join(str(c) for c in action.choices)
    name = str(action.metavar or action.dest or "").upper()
    if action.type is Path or isinstance(action.type, argparse.FileType) or \
            any(w in name for w in _FILE_WORDS):
        return FILES
    return ""


def describe(parser: argparse.ArgumentParser) -> Node:
    node = Node(help=parser.description or "")
    positional: list[str] = []
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            helps = {c.dest: c.help or "" for c in a._choices_actions}
            for name, sub in a.choices.items():
                child = describe(sub)
                child.help = helps.get(name) or child.help
                node.subcommands[name] = child
        elif a.option_strings:
            if a.help == argparse.SUPPRESS:
                continue
            node.options.append(Option(tuple(a.option_strings), _one_line(a.help or ""),
                                       a.nargs != 0, _values(a) if a.nargs != 0 else ""))
        else:
            v = _values(a)
            if v:
                positional.append(v)
    choices = [v for v in positional if v != FILES]
    node.positional = " ".join(choices) if choices else (FILES if positional else "")
    return node


def _one_line(text: str) -> str:
    return " ".join(text.replace("%%", "%").split())


def tree() -> dict[str, Node]:
    return {prog: describe(parser_for(prog)) for prog in PROGRAMS}


def _walk(key: str, node: Node) -> Iterator[tuple[str, Node]]:
    yield key, node
    for name, child in node.subcommands.items():
        yield from _walk(f"{key} {name}", child)


def _q(text: str) -> str:
    """Single-quoted for bash and zsh alike."""
    return "'" + text.replace("'", "'\\''") + "'"


def _values_cases(programs: dict[str, Node]) -> list[str]:
    lines = []
    for prog, root in programs.items():
        for key, node in _walk(prog, root):
            for opt in node.options:
                if opt.takes_value and opt.values:
                    for flag in opt.flags:
                        lines.append(f"    {_q(key + '|' + flag)}) echo {_q(opt.values)};;")
            if node.positional:
                lines.append(f"    {_q(key + '|')}) echo {_q(node.positional)};;")
    return lines


def _values_function(programs: dict[str, Node]) -> str:
    """The shell function both scripts share: the values an option (or the positionals) take."""
    cases = "\n".join(_values_cases(programs))
    return (f'_movex_values() {{  # KEY OPTION (empty: the positionals): the choices, {FILES},'
            f' or nothing\n  case "$1|$2" in\n{cases}\n  esac\n}}\n')


def bash_script(programs: dict[str, Node] | None = None) -> str:
    programs = programs if programs is not None else tree()
    nodes = []
    for prog, root in programs.items():
        for key, node in _walk(prog, root):
            flags = [f for o in node.options for f in o.flags]
            vals = [f for o in node.options if o.takes_value for f in o.flags]
            nodes.append(f"    {_q(key)}) _mx_subs={_q(' '.join(node.subcommands))}; "
                         f"_mx_opts={_q(' '.join(flags))}; _mx_vals={_q(' '.join(vals))};;")
    names = " ".join(programs)
    return f"""# bash completion for {names}
# Generated from the commands' own parsers by `python -m movexd.completion bash`; do not edit.
# Load it with: source <(movexctl completion bash)   (make install puts it where bash finds it)

_movex_node() {{  # KEY: sets _mx_subs, _mx_opts, _mx_vals (options that take a value)
  _mx_subs=""; _mx_opts=""; _mx_vals=""
  case "$1" in
{chr(10).join(nodes)}
  esac
}}

{_values_function(programs)}
_movex() {{
  local cur="${{COMP_WORDS[COMP_CWORD]}}" key="${{COMP_WORDS[0]##*/}}" w i skip=0 v
  local _mx_subs _mx_opts _mx_vals
  for ((i = 1; i < COMP_CWORD; i++)); do
    w="${{COMP_WORDS[i]}}"
    if ((skip)); then skip=0; continue; fi
    _movex_node "$key"
    if [[ " $_mx_vals " == *" $w "* ]]; then skip=1
    elif [[ -n "$w" && " $_mx_subs " == *" $w "* ]]; then key="$key $w"
    fi
  done
  _movex_node "$key"
  if ((skip)); then
    v="$(_movex_values "$key" "${{COMP_WORDS[COMP_CWORD-1]}}")"
  elif [[ "$cur" == -* ]]; then
    COMPREPLY=($(compgen -W "$_mx_opts" -- "$cur")); return 0
  else
    v="$(_movex_values "$key" "")"
  fi
  if [[ "$v" == "{FILES}" ]]; then
    compopt -o filenames 2>/dev/null; COMPREPLY=($(compgen -f -- "$cur"))
  else
    ((skip)) || v="$_mx_subs $v"
    COMPREPLY=($(compgen -W "$v" -- "$cur"))
  fi
  return 0
}}

complete -F _movex {names}
"""


def _zsh_item(name: str, text: str) -> str:
    return _q(name.replace(":", "\\:") + (":" + text if text else ""))


def zsh_script(programs: dict[str, Node] | None = None) -> str:
    programs = programs if programs is not None else tree()
    nodes = []
    for prog, root in programs.items():
        for key, node in _walk(prog, root):
            subs = " ".join(_zsh_item(n, c.help) for n, c in
                            node.subcommands.items())
            opts = " ".join(_zsh_item(f, o.help) for o in node.options for f in o.flags)
            vals = " ".join(_q(f) for o in node.options if o.takes_value for f in o.flags)
            names_ = " ".join(_q(n) for n in node.subcommands)
            nodes.append(f"    {_q(key)}) _mx_subs=({subs}); _mx_names=({names_}); "
                         f"_mx_opts=({opts}); _mx_vals=({vals});;")
    names = " ".join(programs)
    return f"""#compdef {names}
# zsh completion for {names}
# Generated from the commands' own parsers by `python -m movexd.completion zsh`; do not edit.
# Installed as _movex in a directory of $fpath, or: source <(movexctl completion zsh)

_movex_node() {{  # KEY: sets _mx_subs (name:help), _mx_names, _mx_opts, _mx_vals
  _mx_subs=(); _mx_names=(); _mx_opts=(); _mx_vals=()
  case "$1" in
{chr(10).join(nodes)}
  esac
}}

{_values_function(programs)}
_movex() {{
  local key="${{words[1]:t}}" w v i skip=0
  local -a _mx_subs _mx_names _mx_opts _mx_vals
  for ((i = 2; i < CURRENT; i++)); do
    w="${{words[i]}}"
    if ((skip)); then skip=0; continue; fi
    _movex_node "$key"
    if (( ${{_mx_vals[(Ie)$w]}} )); then skip=1
    elif [[ -n "$w" ]] && (( ${{_mx_names[(Ie)$w]}} )); then key="$key $w"
    fi
  done
  _movex_node "$key"
  if ((skip)); then
    v="$(_movex_values "$key" "${{words[CURRENT-1]}}")"
  elif [[ "${{words[CURRENT]}}" == -* ]]; then
    _describe -t options option _mx_opts; return
  else
    v="$(_movex_values "$key" "")"
    (( ${{#_mx_subs}} )) && _describe -t commands command _mx_subs
  fi
  if [[ "$v" == "{FILES}" ]]; then _files
  elif [[ -n "$v" ]]; then compadd -- ${{=v}}
  fi
}}

if [[ "${{funcstack[1]}}" == _movex ]]; then
  _movex "$@"
else
  compdef _movex {names}
fi
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m movexd.completion",
                                description="Print a shell completion script for every "
                                            "movexd command, or the command names.")
    p.add_argument("what", choices=("bash", "zsh", "commands"))
    a = p.parse_args(argv)
    if a.what == "commands":
        sys.stdout.write("".join(f"{name}\n" for name in PROGRAMS))
    else:
        sys.stdout.write(bash_script() if a.what == "bash" else zsh_script())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
