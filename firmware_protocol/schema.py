"""The protocol schema: a small parser for ``movex.dbc`` and the schema identity.

The DBC is the single source of truth; this module reads the subset of DBC syntax the file uses
(VERSION, BU_, VAL_TABLE_, BO_/SG_, CM_, BA_DEF_, BA_DEF_DEF_, BA_, VAL_) without cantools, so the
runtime codec does not depend on it. cantools reads the same file in the tests.

Schema identity: ``SCHEMA_CRC32`` is zlib's CRC-32 of the *normalised* DBC text:

1. the file is decoded as UTF-8 and CRLF / lone CR line endings become LF;
2. every ``CM_ ... "...";`` statement is removed (comments are documentation, not wire format);
3. each line is stripped and every run of spaces/tabs becomes one space;
4. empty lines are dropped; the remaining lines are joined with LF (no trailing LF);
5. the result is encoded as UTF-8 and hashed with ``zlib.crc32``.

So re-indenting, CRLF conversion or editing comments keep the hash; any change to ids, signals,
scales, ranges, value tables or attributes changes it.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

DBC_PATH = Path(__file__).with_name("movex.dbc")


class SchemaError(ValueError):
    """The DBC text is malformed or breaks a rule of this protocol."""


@dataclass(frozen=True)
class SignalSpec:
    name: str
    start_bit: int
    length: int
    signed: bool
    scale: int | float
    offset: int | float
    minimum: int | float
    maximum: int | float
    unit: str
    little_endian: bool = True
    choices: dict[int, str] = field(default_factory=dict)
    comment: str = ""

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def is_integer(self) -> bool:
        """Physical value equals the raw integer (scale 1, offset 0)."""
        return isinstance(self.scale, int) and self.scale == 1 and self.offset == 0


@dataclass(frozen=True)
class MessageSpec:
    frame_id: int
    name: str
    length: int
    sender: str
    signals: tuple[SignalSpec, ...]
    cycle_time_ms: int | None = None
    send_type: str = ""
    comment: str = ""

    def signal(self, name: str) -> SignalSpec:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"{self.name} has no signal {name!r}")


@dataclass(frozen=True)
class Schema:
    version: str
    nodes: tuple[str, ...]
    messages: tuple[MessageSpec, ...]
    value_tables: dict[str, dict[int, str]]
    attributes: dict[str, int | float | str]
    attribute_ranges: dict[str, tuple[int | float, int | float]]
    comment: str

    def message(self, name: str) -> MessageSpec:
        for m in self.messages:
            if m.name == name:
                return m
        raise KeyError(f"no message {name!r}")


def _num(text: str) -> int | float:
    text = text.strip()
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    return float(text)


_CM_RE = re.compile(
    r'CM_\s+(?:(?:BO_\s+(?P<bo>\d+)|SG_\s+(?P<sgm>\d+)\s+(?P<sg>\w+)|BU_\s+(?P<bu>\w+)|EV_\s+\w+)\s+)?'
    r'"(?P<text>[^"]*)"\s*;',
    re.DOTALL,
)
_BO_RE = re.compile(r"BO_\s+(\d+)\s+(\w+)\s*:\s*(\d+)\s+(\w+)$")
_SG_RE = re.compile(
    r'SG_\s+(\w+)\s*:\s*(\d+)\|(\d+)@([01])([+-])\s*\(([^,]+),([^)]+)\)\s*'
    r'\[([^|]+)\|([^\]]+)\]\s*"([^"]*)"\s*(.*)$'
)
_PAIRS_RE = re.compile(r'(-?\d+)\s+"([^"]*)"')
_VAL_TABLE_RE = re.compile(r"VAL_TABLE_\s+(\w+)\s+(.*);$")
_VAL_RE = re.compile(r"VAL_\s+(\d+)\s+(\w+)\s+(.*);$")
_BA_DEF_RE = re.compile(
    r'BA_DEF_\s+(BO_|SG_|BU_|EV_)?\s*"(\w+)"\s+(INT|HEX|FLOAT|STRING|ENUM)\s*(.*?)\s*;$'
)
_BA_DEF_DEF_RE = re.compile(r'BA_DEF_DEF_\s+"(\w+)"\s+(.*?)\s*;$')
_BA_BO_RE = re.compile(r'BA_\s+"(\w+)"\s+BO_\s+(\d+)\s+(.*?)\s*;$')
_BA_GLOBAL_RE = re.compile(r'BA_\s+"(\w+)"\s+([^\s;]+|"[^"]*")\s*;$')


def _pairs(text: str) -> dict[int, str]:
    return {int(v): label for v, label in _PAIRS_RE.findall(text)}


def _attr_value(raw: str, kind: str, enum_values: list[str]) -> int | float | str:
    raw = raw.strip()
    if raw.startswith('"'):
        return raw.strip('"')
    if kind == "ENUM":
        return enum_values[int(raw)]
    return _num(raw)


def parse_dbc(text: str) -> Schema:
    """Parse DBC text into a Schema and check the protocol's layout rules."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    comments: dict[tuple[str, ...], str] = {}
    for cm in _CM_RE.finditer(text):
        if cm.group("bo"):
            comments[("BO", cm.group("bo"))] = cm.group("text")
        elif cm.group("sg"):
            comments[("SG", cm.group("sgm"), cm.group("sg"))] = cm.group("text")
        elif cm.group("bu"):
            comments[("BU", cm.group("bu"))] = cm.group("text")
        else:
            comments[("NET",)] = cm.group("text")
    body = _CM_RE.sub("", text)

    version = ""
    nodes: tuple[str, ...] = ()
    value_tables: dict[str, dict[int, str]] = {}
    raw_msgs: list[tuple[int, str, int, str, list[tuple[str, ...]]]] = []
    val: dict[tuple[int, str], dict[int, str]] = {}
    attr_defs: dict[str, tuple[str, str, list[str]]] = {}
    attr_ranges: dict[str, tuple[int | float, int | float]] = {}
    attr_defaults: dict[str, str] = {}
    msg_attrs: dict[tuple[int, str], str] = {}
    global_attrs: dict[str, str] = {}
    in_ns = False
    for lineno, line in enumerate(body.split("\n"), 1):
        s = line.strip()
        if not s:
            continue
        if in_ns and line[:1] in (" ", "\t"):
            continue
        in_ns = False
        where = f"movex.dbc line {lineno}: {s[:60]!r}"
        if s.startswith("VERSION"):
            m = re.fullmatch(r'VERSION\s+"([^"]*)"', s)
            if not m:
                raise SchemaError(f"{where}: bad VERSION")
            version = m.group(1)
        elif s.startswith("NS_"):
            in_ns = True
        elif s.startswith("BS_"):
            pass
        elif s.startswith("BU_"):
            nodes = tuple(s.split(":", 1)[1].split())
        elif s.startswith("VAL_TABLE_"):
            m = _VAL_TABLE_RE.fullmatch(s)
            if not m:
                raise SchemaError(f"{where}: bad VAL_TABLE_")
            value_tables[m.group(1)] = _pairs(m.group(2))
        elif s.startswith("BO_"):
            m = _BO_RE.fullmatch(s)
            if not m:
                raise SchemaError(f"{where}: bad BO_")
            raw_msgs.append((int(m.group(1)), m.group(2), int(m.group(3)), m.group(4), []))
        elif s.startswith("SG_"):
            m = _SG_RE.fullmatch(s)
            if not m or not raw_msgs:
                raise SchemaError(f"{where}: bad SG_ (or SG_ before any BO_)")
            raw_msgs[-1][4].append(m.groups())
        elif s.startswith("BA_DEF_DEF_"):
            m = _BA_DEF_DEF_RE.fullmatch(s)
            if not m:
                raise SchemaError(f"{where}: bad BA_DEF_DEF_")
            attr_defaults[m.group(1)] = m.group(2)
        elif s.startswith("BA_DEF_"):
            m = _BA_DEF_RE.fullmatch(s)
            if not m:
                raise SchemaError(f"{where}: bad BA_DEF_")
            obj, name, kind, rest = m.groups()
            enum_values = re.findall(r'"([^"]*)"', rest) if kind == "ENUM" else []
            attr_defs[name] = (obj or "", kind, enum_values)
            if kind in ("INT", "HEX", "FLOAT") and rest:
                lo, hi = rest.split()
                attr_ranges[name] = (_num(lo), _num(hi))
        elif s.startswith("BA_"):
            m = _BA_BO_RE.fullmatch(s)
            if m:
                msg_attrs[(int(m.group(2)), m.group(1))] = m.group(3)
                continue
            m = _BA_GLOBAL_RE.fullmatch(s)
            if not m:
                raise SchemaError(f"{where}: unsupported BA_ form")
            global_attrs[m.group(1)] = m.group(2)
        elif s.startswith("VAL_"):
            m = _VAL_RE.fullmatch(s)
            if not m:
                raise SchemaError(f"{where}: bad VAL_")
            val[(int(m.group(1)), m.group(2))] = _pairs(m.group(3))
        else:
            raise SchemaError(f"{where}: unsupported DBC statement")

    def attr(name: str, raw: str | None) -> int | float | str | None:
        if raw is None:
            raw = attr_defaults.get(name)
        if raw is None:
            return None
        kind, enum_values = attr_defs[name][1], attr_defs[name][2]
        return _attr_value(raw, kind, enum_values)

    messages = []
    for frame_id, name, length, sender, sigs in raw_msgs:
        specs = []
        for g in sigs:
            sname, start, slen, order, sign, scale, offset, lo, hi, unit, _rx = g
            specs.append(
                SignalSpec(
                    name=sname, start_bit=int(start), length=int(slen), signed=sign == "-",
                    scale=_num(scale), offset=_num(offset), minimum=_num(lo), maximum=_num(hi),
                    unit=unit, little_endian=order == "1",
                    choices=val.get((frame_id, sname), {}),
                    comment=comments.get(("SG", str(frame_id), sname), ""),
                )
            )
        cycle = attr("GenMsgCycleTime", msg_attrs.get((frame_id, "GenMsgCycleTime")))
        send = attr("GenMsgSendType", msg_attrs.get((frame_id, "GenMsgSendType")))
        messages.append(
            MessageSpec(
                frame_id=frame_id, name=name, length=length, sender=sender, signals=tuple(specs),
                cycle_time_ms=int(cycle) if cycle else None,
                send_type=str(send) if send is not None else "",
                comment=comments.get(("BO", str(frame_id)), ""),
            )
        )
    attributes: dict[str, int | float | str] = {}
    for name, (obj, _kind, _ev) in attr_defs.items():
        if obj == "":
            v = attr(name, global_attrs.get(name))
            if v is not None:
                attributes[name] = v
    schema = Schema(
        version=version, nodes=nodes, messages=tuple(messages), value_tables=value_tables,
        attributes=attributes, attribute_ranges=attr_ranges, comment=comments.get(("NET",), ""),
    )
    _check(schema)
    return schema


def _check(schema: Schema) -> None:
    """Rules the codecs rely on: 8-byte frames, byte-aligned LE integer signals, crc8 in byte 7."""
    ids: set[int] = set()
    names: set[str] = set()
    for m in schema.messages:
        if m.frame_id in ids or m.name in names:
            raise SchemaError(f"duplicate message id or name: {m.name} 0x{m.frame_id:03X}")
        ids.add(m.frame_id)
        names.add(m.name)
        if not 0 <= m.frame_id <= 0x7FF:
            raise SchemaError(f"{m.name}: id 0x{m.frame_id:X} is not an 11-bit id")
        if m.length != 8:
            raise SchemaError(f"{m.name}: length {m.length}, the protocol uses 8-byte frames")
        used = 0
        for s in m.signals:
            if not s.little_endian:
                raise SchemaError(f"{m.name}.{s.name}: big-endian signals are not supported")
            if s.start_bit % 8 or s.length not in (8, 16, 32):
                raise SchemaError(
                    f"{m.name}.{s.name}: signals must be byte-aligned and 8/16/32 bits wide"
                )
            mask = ((1 << s.length) - 1) << s.start_bit
            if mask & used or s.start_bit + s.length > 64:
                raise SchemaError(f"{m.name}.{s.name}: overlaps another signal or the frame end")
            used |= mask
            phys = sorted((s.raw_min * s.scale + s.offset, s.raw_max * s.scale + s.offset))
            eps = abs(s.scale) * 1e-6
            if s.minimum < phys[0] - eps or s.maximum > phys[1] + eps or s.minimum > s.maximum:
                raise SchemaError(
                    f"{m.name}.{s.name}: range [{s.minimum}, {s.maximum}] exceeds what "
                    f"{s.length} bits at scale {s.scale} can hold [{phys[0]}, {phys[1]}]"
                )
        crc = [s for s in m.signals if s.name == "crc8"]
        if not crc or crc[0].start_bit != 56 or crc[0].length != 8 or crc[0].signed:
            raise SchemaError(f"{m.name}: byte 7 must be the unsigned 8-bit signal crc8")


def normalise_dbc_text(text: str) -> str:
    """Canonical form of DBC text used for the schema hash (see the module docstring)."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    text = _CM_RE.sub("", text)
    lines = (re.sub(r"[ \t]+", " ", line).strip() for line in text.split("\n"))
    return "\n".join(line for line in lines if line)


def schema_crc32_of(text: str) -> int:
    """CRC-32 (zlib) of the normalised DBC text."""
    return zlib.crc32(normalise_dbc_text(text).encode("utf-8")) & 0xFFFFFFFF


def _version_tuple(version: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)\.(\d+)", version)
    if not m:
        raise SchemaError(f"DBC VERSION must be 'major.minor', got {version!r}")
    return int(m.group(1)), int(m.group(2))


DBC_TEXT = DBC_PATH.read_text(encoding="utf-8")
SCHEMA = parse_dbc(DBC_TEXT)
SCHEMA_CRC32: int = schema_crc32_of(DBC_TEXT)
PROTOCOL_VERSION: tuple[int, int] = _version_tuple(SCHEMA.version)

# Command timeout rule, from the DBC's CmdTimeoutMs attribute (definition range and value).
CMD_TIMEOUT_MS_DEFAULT: int = int(SCHEMA.attributes["CmdTimeoutMs"])
CMD_TIMEOUT_MS_MIN: int = int(SCHEMA.attribute_ranges["CmdTimeoutMs"][0])
CMD_TIMEOUT_MS_MAX: int = int(SCHEMA.attribute_ranges["CmdTimeoutMs"][1])
LINK_LOST_MISSED_FRAMES: int = int(SCHEMA.attributes["LinkLostMissedFrames"])

# Board-clocked streaming: SET_CONFIG STREAM_PERIOD_US takes 0 (host-clocked, the boot default)
# or a timer period within the DBC's StreamPeriodUs range; its value is the nominal period.
STREAM_PERIOD_US_NOMINAL: int = int(SCHEMA.attributes["StreamPeriodUs"])
STREAM_PERIOD_US_MIN: int = int(SCHEMA.attribute_ranges["StreamPeriodUs"][0])
STREAM_PERIOD_US_MAX: int = int(SCHEMA.attribute_ranges["StreamPeriodUs"][1])
