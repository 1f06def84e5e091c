"""`movexctl`'s sim_inject hook refuses a malformed injection with what is allowed (never
`internal`)."""

import pytest

from movexd.control import Refused
from movexd.runtime import SimHardware


class _Imu:
    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        return lambda *a: self.calls.append((name, a))


@pytest.mark.parametrize("kind,match", [("imu-nan=abc", "whole number of packets"),
                                        ("imu-nan=0", "whole number"),
                                        ("imu-freeze=3", "takes no argument"),
                                        ("encoder-freeze=Q", "bad argument"),
                                        ("no-such-thing", "unknown injection")])
def test_bad_injections_are_refused_with_the_rule(kind, match):
    hw = SimHardware(stm32=None, imu=_Imu(), imu_port=None)
    with pytest.raises(Refused, match=match):
        hw.inject(kind)


def test_good_imu_injections_reach_the_simulator():
    imu = _Imu()
    hw = SimHardware(stm32=None, imu=imu, imu_port=None)
    hw.inject("imu-nan=5")
    hw.inject("imu-freeze")
    hw.inject("imu-unflip")
    assert imu.calls == [("inject_nan", (5,)), ("freeze", ()), ("flip", (False,))]
