"""The simulated IMU as its own process, as deployed: configure, stream, faults, SIGTERM."""

import signal
import statistics
import subprocess
import sys
import time

import pytest

from firmware_protocol.sim.gait import FourierGait
from movexd.imu import DEFAULT_FILTER_FIELDS, ImuSession, MountingCalibration, phi_and_rate


@pytest.fixture
def sim_process():
    epoch = time.monotonic_ns()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "movexd.imu.sim",
            "--stride",
            "1.2",
            "--epoch-ns",
            str(epoch),
            "--mounting",
            "+x,-z,+y",
            "--seed",
            "1",
            "--noise",  # exact values: this checks the transport, not the sensor model
            "0",
            "--gyro-noise",
            "0",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/"), path
    yield proc, path, epoch
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_full_session_over_a_pty_to_another_process(sim_process):
    proc, path, epoch = sim_process
    gait = FourierGait(stride_s=1.2)
    mount = MountingCalibration.from_axes("+x", "-z", "+y")
    sess = ImuSession.open(path, 115200, rate_hz=250, target_baud=460800,
                           filter_fields=(*DEFAULT_FILTER_FIELDS, "filter_timestamp"))
    got = []
    reader = sess.start_reader(on_sample=got.append)
    deadline = time.monotonic() + 5
    while len(got) < 400 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(got) >= 400
    # Against the device timestamp: exact to float32. Against the host receive time, as the
    # daemon uses it: off only by the transport latency times dphi.
    dev_err = [abs(phi_and_rate(s, mount)[0] - gait.sample(s.device_time_s).phi) for s in got]
    # Skip the first 100 ms: packets queued between RESUME and the reader's start all get the
    # same receive time.
    steady = [s for s in got if s.recv_ns > got[0].recv_ns + 100_000_000]
    host_err = [
        abs(phi_and_rate(s, mount)[0] - gait.sample((s.recv_ns - epoch) * 1e-9).phi)
        for s in steady
    ]
    assert max(dev_err) < 1e-4
    # |dphi| <= ~2.5 rad/s here; 0.02 rad allows ~8 ms of wire time plus delay on a busy host,
    # and still catches a wrong epoch or sign (errors of 0.1-1 rad).
    assert statistics.median(host_err) < 0.02
    # Fault commands on the simulator's stdin: the stream stops, the sample goes stale.
    proc.stdin.write("stop\n")
    proc.stdin.flush()
    time.sleep(0.3)
    assert reader.age_ns() > 200e6
    proc.stdin.write("resume\n")
    proc.stdin.flush()
    time.sleep(0.2)
    assert reader.age_ns() < 50e6
    sess.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=5) == 0
    assert "packets" in proc.stderr.read()
