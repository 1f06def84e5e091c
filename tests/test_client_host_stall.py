"""A host stall (the daemon stopped or starved) is not an MCU reboot (found by the HIL SIGSTOP
case: frames buffered during the stop arrive late and together)."""

from tests.test_client import make


def test_time_sync_frames_buffered_during_a_host_stall_are_not_a_reboot():
    c, link = make()
    link.push_msg("TIME_SYNC", mcu_time_us=5_000_000, sample_counter=0, counter=0)
    c.poll()
    link.t += 2_500_000_000  # stopped 2.5 s; the MCU's next frames waited in the buffer
    for i in range(1, 5):
        link.push_msg("TIME_SYNC", mcu_time_us=5_000_000 + 100_000 * i, sample_counter=0, counter=i)
    c.poll()
    assert c.health.reboots_detected == 0


def test_u32_wrap_is_not_a_reboot_but_a_clock_going_back_is():
    c, link = make()
    link.push_msg("TIME_SYNC", mcu_time_us=0xFFFFFFFF - 50_000, sample_counter=0, counter=0)
    c.poll()
    link.t += 100_000_000
    link.push_msg("TIME_SYNC", mcu_time_us=50_000, sample_counter=0, counter=1)
    c.poll()
    assert c.health.reboots_detected == 0
    link.t += 100_000_000
    # no: 1 h ahead...
    link.push_msg("TIME_SYNC", mcu_time_us=3_600_000_000, sample_counter=0, counter=2)
    c.poll()
    link.t += 100_000_000
    # ...then back to boot: restart
    link.push_msg("TIME_SYNC", mcu_time_us=6_000, sample_counter=0, counter=0)
    c.poll()
    assert c.health.reboots_detected == 1 and not c.handshake_ok
