"""Configure-and-stream sessions against the simulated IMU (in-process, over a pty)."""

import math
import statistics
import time

import pytest

from firmware_protocol.sim.gait import FourierGait
from movexd.imu import (
    DEFAULT_FILTER_FIELDS,
    ImuConfigError,
    ImuNackError,
    ImuSession,
    ImuTimeoutError,
    MountingCalibration,
    phi_and_rate,
    plan_streams,
)
from movexd.imu import commands as cmd
from movexd.imu.fields import FILTER_SET
from movexd.imu.sim import SimulatedImu

# the cycle's fields plus the device's time of each sample, to compare with the gait
TIMED = (*DEFAULT_FILTER_FIELDS, "filter_timestamp")


@pytest.fixture
def sim():
    s = SimulatedImu(FourierGait(stride_s=1.1), seed=7)
    s.start_pty()
    yield s
    s.stop()


def wait_for(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_session_configures_switches_baud_and_streams_phi_matching_the_gait(sim):
    mount = MountingCalibration.from_axes("+x", "-z", "+y")
    sim.mounting = mount
    sess = ImuSession.open(sim.path, 115200, rate_hz=500, target_baud=921600,
                           filter_fields=TIMED)
    try:
        assert sess.device_info is not None and sess.device_info.model_name == "3DM-CX5-25"
        assert sess.base_rates_hz == {FILTER_SET: 500} and sim.baud == 921600
        got = []
        reader = sess.start_reader(on_sample=got.append)
        assert wait_for(lambda: len(got) >= 250)
        c = reader.counters()
        assert c.checksum_errors == 0 and c.unknown_fields == 0
        # ~500 Hz: device timestamps 2 ms apart
        dts = [b.device_time_s - a.device_time_s for a, b in zip(got, got[1:], strict=False)]
        assert statistics.median(dts) == pytest.approx(0.002, abs=1e-6)
        # phi vs the trajectory at the device timestamp (float32 on the wire).
        for s in got:
            assert s.valid
            phi, dphi = phi_and_rate(s, mount)
            g = sim.gait.sample(s.device_time_s)
            assert phi == pytest.approx(g.phi, abs=1e-4)
            assert dphi == pytest.approx(g.dphi, abs=1e-4)
        assert reader.latest() is got[-1] or reader.latest().recv_ns >= got[-1].recv_ns
        assert 0 <= reader.age_ns() < 1e9
    finally:
        sess.close()
    assert not sim.streaming  # close() idles the device


def test_nack_bad_parameter_names_the_command(sim):
    sess = ImuSession(
        __import__("movexd.imu.session", fromlist=["open_serial"]).open_serial(sim.path, 115200),
        sim.path,
        115200,
    )
    try:
        with pytest.raises(ImuNackError, match="refused filter message format: bad parameter") as e:
            sess.command(cmd.message_format(FILTER_SET, [(0x77, 1)]))
        assert e.value.code == 0x03
        with pytest.raises(ImuNackError, match="unknown command"):
            sess.command(cmd.Command(0x0C, 0x7E))
    finally:
        sess.close()


def test_rate_that_does_not_divide_the_base_rate_lists_possible_rates(sim):
    with pytest.raises(
        ImuConfigError,
        match=r"300 Hz does not divide .* 500 Hz; possible rates: 500, 250, 125, 100",
    ):
        ImuSession.open(sim.path, 115200, rate_hz=300, target_baud=921600)


def test_silent_device_gives_a_clear_error_quickly_not_a_hang(sim):
    sim.mute()
    t0 = time.monotonic()
    with pytest.raises(
        ImuTimeoutError, match=f"IMU on {sim.path} did not answer PING at 115200 baud"
    ):
        ImuSession.open(sim.path, 115200, rate_hz=100, timeout_s=0.1, retries=2)
    assert time.monotonic() - t0 < 2.0


def test_wrong_baud_does_not_answer_ping(sim):
    # The device is at 115200; the host tries 921600 and must be told so.
    with pytest.raises(ImuTimeoutError, match="did not answer PING at 921600 baud"):
        ImuSession.open(sim.path, 921600, rate_hz=100, timeout_s=0.1, retries=2)


def test_bandwidth_that_cannot_fit_the_baud_is_refused_before_opening():
    with pytest.raises(
        ImuConfigError, match=r"needs 250 kbit/s .* 217 % of 115200 baud.*set baud >= 460800"
    ):
        plan_streams(500, 115200)
    with pytest.raises(ImuConfigError, match="79 % of 921600"):  # design note: too tight
        plan_streams(
            500,
            921600,
            imu_fields=["scaled_accel_g", "scaled_gyro_rad_s", "gps_timestamp"],
            imu_rate_hz=1000,
        )
    plan = plan_streams(
        500,
        921600,
        filter_fields=(),
        imu_fields=["scaled_accel_g", "scaled_gyro_rad_s", "gps_timestamp"],
        imu_rate_hz=1000,
    )
    assert plan.packet_bytes(0x80) == 48  # example B
    with pytest.raises(ImuConfigError, match="not a known field"):
        plan_streams(100, 921600, filter_fields=["filter_quaternoin"])


def test_stream_faults_are_visible_to_the_consumer(sim):
    sess = ImuSession.open(sim.path, 115200, rate_hz=500, target_baud=921600)
    try:
        reader = sess.start_reader()
        assert wait_for(lambda: reader.counters().samples > 50)
        sim.inject_nan(1000)
        assert wait_for(
            lambda: (
                reader.latest() is not None
                and "not finite" in (reader.latest().invalid_reason() or "")
            )
        )
        sim.faults.nan_packets = 0
        sim.inject_invalid(1000)
        assert wait_for(lambda: "valid flag is 0" in (reader.latest().invalid_reason() or ""))
        sim.faults.invalid_packets = 0
        sim.inject_corruption(20)
        assert wait_for(lambda: reader.counters().checksum_errors >= 20)
        assert wait_for(lambda: reader.latest().valid)
        sim.stop_stream()
        time.sleep(0.2)
        assert reader.age_ns() > 150e6  # stale: the daemon's age check fires
        sim.resume_stream()
        assert wait_for(lambda: reader.age_ns() < 50e6)
    finally:
        sess.close()


def test_dropouts_and_noise_still_give_phi_within_tolerance():
    sim = SimulatedImu(
        FourierGait(), attitude_noise_rad=0.005, gyro_noise_rad_s=0.01, dropout_prob=0.2, seed=3
    )
    sim.start_pty()
    try:
        sess = ImuSession.open(sim.path, 115200, rate_hz=500, target_baud=921600,
                               filter_fields=TIMED)
        got = []
        sess.start_reader(on_sample=got.append)
        assert wait_for(lambda: len(got) >= 200)
        sess.close()
        m = MountingCalibration()
        errs = [abs(phi_and_rate(s, m)[0] - sim.gait.sample(s.device_time_s).phi) for s in got]
        assert max(errs) < 0.05 and statistics.mean(errs) < 0.01
        assert 0.1 < sim.stats.dropped / (sim.stats.dropped + len(got)) < 0.3
    finally:
        sim.stop()
    assert not math.isnan(errs[0])
