"""Hostile files, bounded: YAML and JSON read under limits, files replaced without following links.

Every file the daemon reads (configuration, controller files, the calibration file) may have
been written by someone careless or hostile. Each is judged before it is parsed:

- a regular file (not a FIFO or device that never ends), at most ``max_bytes``, checked with
  ``fstat`` and a read that stops one byte past the limit;
- UTF-8 text;
- YAML: PyYAML's SafeLoader (no tags that run code) with a composer that counts nodes as it
  builds them, an alias counting as the whole subtree it stands for. An alias bomb ("billion
  laughs") is refused at the alias that crosses ``max_nodes``, before anything is expanded; an
  alias to the collection that contains it (a cycle) is refused; nesting deeper than
  ``max_depth``, counted through aliases, is refused;
- JSON: the bracket nesting is counted before ``json.loads`` (which would recurse).

Refusals raise :class:`FileRefused`, naming the file, the rule, what was found and what is
allowed. The loaders that use this module (config, controller files, calibration) turn it into
their own error. :func:`brief` is the bounded ``repr`` those messages use for values from a file.

:func:`write_atomic` replaces a file through a temporary file created in the target's own
directory with ``O_CREAT | O_EXCL | O_NOFOLLOW`` under a random name, fsync'd, then renamed over
the target. A symbolic link planted at a temporary name makes the creation fail (and another
random name is tried); a symbolic link at the target itself is refused (:class:`UnsafeTarget`):
it is neither followed nor replaced.
"""

from __future__ import annotations

import errno
import json
import os
import re
import reprlib
import secrets
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

__all__ = ["CALIBRATION_JSON", "CONFIG_YAML", "CONTROLLER_YAML", "RULES", "FileRefused",
           "JsonLimits", "UnsafeTarget", "YamlLimits", "brief", "clip", "load_json",
           "load_yaml", "parse_json", "parse_yaml", "read_bounded", "write_atomic"]

KIB = 1024
MIB = 1024 * KIB


@dataclass(frozen=True, slots=True)
class YamlLimits:
    max_bytes: int
    max_depth: int  # nested collections, the document's top-level collection is depth 1
    max_nodes: int  # scalars + collections, every alias counted as the subtree it stands for


@dataclass(frozen=True, slots=True)
class JsonLimits:
    max_bytes: int
    max_depth: int


# The limits (documented in docs/operating.md, "Files the daemon reads"). The shipped files:
# movexd.yaml 5 KB, 125 nodes, depth 4; controllers up to 45 KB, 3 300 nodes, depth 7;
# calibration.json 300 bytes, depth 3. Each limit is 15-80x what a real file needs. The parse
# (pure Python: ~20 µs a node, ~0.25 µs a byte here) of the worst file allowed takes 0.2 s
# (config) and 1 s (controller) here, 11-13x that on a Pi 3B+.
CONFIG_YAML = YamlLimits(max_bytes=256 * KIB, max_depth=32, max_nodes=10_000)
CONTROLLER_YAML = YamlLimits(max_bytes=1 * MIB, max_depth=32, max_nodes=50_000)
CALIBRATION_JSON = JsonLimits(max_bytes=64 * KIB, max_depth=8)


RULES = ("file", "size", "encoding", "yaml", "json", "nesting depth", "nodes", "alias")


class FileRefused(ValueError):
    """A file refused before or while it was parsed: file, rule, what was found, what is allowed.

    ``rule`` is one of RULES.
    """

    def __init__(self, path: str, rule: str, got: str, allowed: str) -> None:
        self.path, self.rule, self.got, self.allowed = path, rule, got, allowed
        super().__init__(f"{path}: {rule}: {got}; allowed: {allowed}")


class UnsafeTarget(OSError):
    """write_atomic refused a target that is a symbolic link or not a regular file."""

    def __init__(self, path: str, what: str) -> None:
        self.path, self.what = path, what
        super().__init__(errno.ELOOP if what == "a symbolic link" else errno.EINVAL,
                         f"{path} is {what}")

    def __str__(self) -> str:
        return (f"{self.path} is {self.what}: refusing to replace it (a link is never followed "
                "or replaced); remove it, or point the setting at the real file")


# --- bounded messages ------------------------------------------------------------------------

_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxdict = _REPR.maxlist = _REPR.maxtuple = _REPR.maxset = _REPR.maxfrozenset = 6
_REPR.maxstring = _REPR.maxother = 60
_REPR.maxlong = 40


def clip(text: str, limit: int = 120) -> str:
    """``text`` cut to at most ``limit`` characters (an ellipsis marks the cut)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def brief(value: Any, limit: int = 120) -> str:
    """A ``repr`` bounded in size and in work, for messages about values read from a file.

    Nested containers are shown three levels deep and six items wide, so a value built from
    aliases costs the same as any other."""
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a message must not fail on an odd value
        text = f"<{type(value).__name__}>"
    return clip(text, limit)


# --- reading ---------------------------------------------------------------------------------


def _size(n: int) -> str:
    if n >= MIB:
        return f"{n / MIB:.1f} MiB"
    return f"{n / KIB:.1f} KiB" if n >= KIB else f"{n} bytes"


def read_bounded(path: str | os.PathLike[str], max_bytes: int) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``; FileRefused otherwise."""
    p = os.fspath(path)
    allowed = f"at most {_size(max_bytes)} ({max_bytes} bytes)"
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer (it is refused just below)
        fd = os.open(p, os.O_RDONLY | os.O_CLOEXEC | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as e:
        raise FileRefused(p, "file", f"cannot read it ({e.strerror or e})",
                          "a readable regular file") from None
    except ValueError:  # an embedded NUL in the name
        raise FileRefused(p, "file", "the name holds a NUL byte", "a file path") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileRefused(p, "file", "not a regular file (a FIFO, device or directory)",
                              "a regular file")
        if st.st_size > max_bytes:
            raise FileRefused(p, "size", f"{_size(st.st_size)} ({st.st_size} bytes)", allowed)
        chunks: list[bytes] = []
        left = max_bytes + 1  # one byte past the limit tells a file that grew while read
        while left > 0:
            b = os.read(fd, min(left, 64 * KIB))
            if not b:
                break
            chunks.append(b)
            left -= len(b)
    except OSError as e:
        raise FileRefused(p, "file", f"cannot read it ({e.strerror or e})",
                          "a readable regular file") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > max_bytes:
        raise FileRefused(p, "size", f"more than {max_bytes} bytes (it grew while read)", allowed)
    return data


def _text(path: str, data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FileRefused(path, "encoding", f"byte {e.start} is not UTF-8",
                          "UTF-8 text") from None


# --- YAML ------------------------------------------------------------------------------------


class _Refusal(Exception):
    """Raised inside the composer; carries what FileRefused needs but the file's name."""

    def __init__(self, rule: str, got: str, allowed: str) -> None:
        super().__init__(rule, got, allowed)
        self.rule, self.got, self.allowed = rule, got, allowed


def _value_error(e: BaseException) -> str:
    if "integer string conversion" in str(e):  # Python's own guard, worded for a user
        return f"an integer of more than {sys.get_int_max_str_digits()} digits"
    return clip(str(e), 160)


def _at(mark: Any) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "?"


class _BoundedLoader(yaml.SafeLoader):
    """SafeLoader whose composer counts nodes (aliases as their whole subtree) and depth."""

    def __init__(self, stream: str, limits: YamlLimits) -> None:
        self._limits = limits
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0
        # id(node) -> (nodes in its subtree, aliases expanded; height): known once composed
        self._done: dict[int, tuple[int, int]] = {}

    def _count(self, n: int, mark: Any, alias: str | None) -> None:
        self._nodes += n
        lim = self._limits.max_nodes
        if self._nodes > lim:
            allowed = f"at most {lim} nodes (scalars and collections, aliases expanded)"
            if alias is not None:
                raise _Refusal("alias", f"*{clip(alias, 40)} at {_at(mark)} stands for {n} "
                               f"nodes, which takes the document past {lim}", allowed)
            raise _Refusal("nodes", f"more than {lim} nodes (at {_at(mark)})", allowed)

    def fetch_flow_collection_start(self, TokenClass: Any) -> None:
        # The scanner looks up to 1024 characters ahead for a simple key after each '[' or
        # '{', over every open level: refusing deep flow nesting here, before the composer
        # would, keeps a file of brackets from costing ~1024^2 steps.
        lim = self._limits.max_depth
        if self.flow_level >= lim:
            raise _Refusal("nesting depth", f"more than {lim} levels (at "
                           f"{_at(self.get_mark())})", f"at most {lim} levels")
        super().fetch_flow_collection_start(TokenClass)

    def compose_node(self, parent: Any, index: Any) -> Any:
        lim = self._limits.max_depth
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            node = super().compose_node(parent, index)  # ComposerError if undefined
            done = self._done.get(id(node))
            if done is None:
                raise _Refusal("alias", f"*{clip(event.anchor, 40)} at {_at(event.start_mark)} "
                               "refers to a collection that contains it (a cycle)",
                               "aliases to earlier, complete nodes")
            size, height = done
            if self._depth + height > lim:
                raise _Refusal("nesting depth", f"*{clip(event.anchor, 40)} at "
                               f"{_at(event.start_mark)} nests {self._depth + height} deep",
                               f"at most {lim} levels, aliases expanded")
            self._count(size, event.start_mark, event.anchor)
            return node
        event = self.peek_event()
        collection = not isinstance(event, yaml.ScalarEvent)
        if collection:
            self._depth += 1
            if self._depth > lim:
                raise _Refusal("nesting depth", f"more than {lim} levels (at "
                               f"{_at(event.start_mark)})", f"at most {lim} levels")
        before = self._nodes
        node = super().compose_node(parent, index)
        self._count(1, event.start_mark, None)
        height = 0
        if collection:
            self._depth -= 1
            heights = self._done
            if isinstance(node, yaml.MappingNode):
                height = max((max(heights[id(k)][1], heights[id(v)][1]) for k, v in node.value),
                             default=0)
            elif isinstance(node, yaml.SequenceNode):
                height = max((heights[id(c)][1] for c in node.value), default=0)
        self._done[id(node)] = (self._nodes - before, height + 1)
        return node


def parse_yaml(text: str, source: str, limits: YamlLimits) -> Any:
    """The document in ``text`` (safe types only), composed under ``limits``; FileRefused."""
    loader = None
    try:
        loader = _BoundedLoader(text, limits)  # its reader already refuses control characters
        return loader.get_single_data()
    except _Refusal as r:
        raise FileRefused(source, r.rule, r.got, r.allowed) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e)
        where = f"at {_at(mark)}: " if mark is not None else ""
        raise FileRefused(source, "yaml", clip(f"{where}{problem}", 200), "valid YAML") from None
    except (ValueError, TypeError, OverflowError) as e:
        # a scalar the constructor cannot build: an integer too long, a date like 2024-13-45
        raise FileRefused(source, "yaml", f"a value that cannot be read: {_value_error(e)}",
                          "valid YAML scalars") from None
    finally:
        if loader is not None:
            loader.dispose()


def load_yaml(path: str | os.PathLike[str], limits: YamlLimits) -> Any:
    """Read and parse a YAML file under ``limits``; FileRefused names what was wrong."""
    p = os.fspath(path)
    return parse_yaml(_text(p, read_bounded(p, limits.max_bytes)), p, limits)


# --- JSON ------------------------------------------------------------------------------------

_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_BRACKETS = re.compile(r"[\[\]{}]")


def _json_depth(text: str) -> int:
    depth = deepest = 0
    for m in _BRACKETS.finditer(_JSON_STRING.sub("", text)):
        if m.group() in "[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def parse_json(text: str, source: str, limits: JsonLimits) -> Any:
    """The JSON document in ``text``, its nesting checked before it is parsed; FileRefused."""
    depth = _json_depth(text)
    if depth > limits.max_depth:
        raise FileRefused(source, "nesting depth", f"{depth} levels",
                          f"at most {limits.max_depth} levels")
    try:
        return json.loads(text)
    except ValueError as e:  # JSONDecodeError, or an integer too long
        raise FileRefused(source, "json", _value_error(e), "valid JSON") from None


def load_json(path: str | os.PathLike[str], limits: JsonLimits) -> Any:
    """Read and parse a JSON file under ``limits``; FileRefused names what was wrong."""
    p = os.fspath(path)
    return parse_json(_text(p, read_bounded(p, limits.max_bytes)), p, limits)


# --- writing ---------------------------------------------------------------------------------

_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC


def write_atomic(path: str | os.PathLike[str], data: bytes, *, mode: int = 0o644) -> None:
    """Replace ``path`` with ``data`` at once: a reader sees the old file or the new one, whole.

    The temporary file is created in the target's directory (a rename never crosses file
    systems) under a random name, exclusively and without following links, with ``mode``
    (less the umask, as for any new file). A symbolic link or non-regular file at ``path``
    raises UnsafeTarget; other failures raise OSError and leave no temporary file behind.
    """
    target = Path(path)
    try:
        st = os.lstat(target)
    except FileNotFoundError:
        st = None
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise UnsafeTarget(str(target), "a symbolic link")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise UnsafeTarget(str(target), "not a regular file")
    directory = target.parent
    for _ in range(16):  # a name someone planted something at: draw another
        tmp = directory / f".{target.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, _CREATE, mode)
            break
        except FileExistsError:
            continue
    else:
        raise FileExistsError(errno.EEXIST, "no free temporary name", str(directory))
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:  # the rename itself survives a power cut once the directory is on disk
        dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
