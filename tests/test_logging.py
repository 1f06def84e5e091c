import io
import logging

import pytest

from movexd.logging import configure, get_logger


def test_key_value_one_line():
    buf = io.StringIO()
    configure("info", stream=buf, timestamps=False)
    log = get_logger("telemetry")
    log.info("records_dropped", count=3, path="/var/lib/movexd/x.msgpack")
    log.debug("hidden")
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        log.error("failed", exc_info=True)
    lines = buf.getvalue().splitlines()
    assert lines[0] == ("level='info' event='records_dropped' logger='telemetry' count=3 "
                        "path='/var/lib/movexd/x.msgpack'")
    assert len(lines) == 2
    assert "RuntimeError" in lines[1] and "boom" in lines[1]


def test_stdlib_routed_and_bad_level():
    buf = io.StringIO()
    configure("warning", stream=buf, timestamps=False)
    logging.getLogger("can").warning("bus off")
    logging.getLogger("can").info("quiet")
    assert buf.getvalue().splitlines() == ["level=WARNING logger=can event='bus off'"]
    with pytest.raises(ValueError, match="not one of"):
        configure("loud")
