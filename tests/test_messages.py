"""Refusals say the value as it was given, in the unit it was given in."""

import pytest

from movexd.config import LimitsConfig, RampsConfig
from movexd.control.schema import SchemaError, validate_args
from movexd.safety import Refused, SafetyLayer
from movexd.units import shown


@pytest.mark.parametrize("v,text", [(60.0, "60"), (-0.0, "0"), (0.6000000000010001,
                                    "0.6000000000010001"), (100.0000001, "100.0000001"),
                                    (float("nan"), "nan"), (12, "12"), (1e-7, "1e-07")])
def test_shown_never_rounds_away_the_reason(v, text):
    assert shown(v) == text


def test_loa_refusals_are_in_percent_and_exact():
    s = SafetyLayer(LimitsConfig(), RampsConfig(), 75.0)
    with pytest.raises(Refused) as e:
        s.request_loa(0.6000000000010001)
    assert str(e.value).startswith("LOA 60.00000000010001 % is outside 0..60 %")
    s.request_loa(-0.0)
    assert str(s.loa_target) == "0.0"
    with pytest.raises(SchemaError) as e2:
        validate_args("loa", {"percent": 100.0000001})
    assert "loa 100.0000001 % is out of range: allowed 0..100 %" in e2.value.message
