"""The shipped Foxglove layout: every path it plots names a field of a movexd topic, and it is
what tools/foxglove_layout.py writes."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from movexd.telemetry.record import FIELDS
from movexd.tools.topics import SIDE_SCHEMAS, tick_schemas

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "docs" / "foxglove" / "movexd-layout.json"


def _strings(node):
    if isinstance(node, dict):
        for v in node.values():
            yield from _strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v)
    elif isinstance(node, str):
        yield node


def test_every_path_names_a_topic_field():
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    schemas = {**tick_schemas(FIELDS), **SIDE_SCHEMAS}
    paths = [s for s in _strings(layout) if s.startswith("/movexd/")]
    assert len(paths) >= 10
    for p in paths:
        topic, _, fieldname = p.partition(".")
        assert topic in schemas, p
        if fieldname:
            assert fieldname in schemas[topic]["properties"], p


def test_shipped_layout_is_the_generator_output():
    pytest.importorskip("foxglove.layouts", reason="foxglove-sdk (the live extra) not installed")
    spec = importlib.util.spec_from_file_location("fl", REPO / "tools" / "foxglove_layout.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert LAYOUT.read_text(encoding="utf-8") == mod.layout_json()
