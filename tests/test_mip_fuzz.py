"""Fuzz subset in the default run (1e5 chunks); `python -m movexd.imu.fuzz --n N` for more."""

from movexd.imu.fuzz import FLIP_OPS, FRAMING_OPS, fuzz_field_decoders, run_corrupted, run_random


def test_random_chunks_never_yield_a_packet_or_raise():
    r = run_random(50_000, seed=11)
    assert r.exceptions == 0 and r.packets_yielded == 0
    assert r.bytes_skipped > 0.99 * r.bytes


def test_single_byte_errors_are_never_accepted_and_intact_packets_all_come_through():
    r = run_corrupted(50_000, seed=12, ops=FLIP_OPS)
    assert r.exceptions == 0 and r.bad_accepted == 0
    assert r.corrupted_sent > 10_000
    assert r.intact_recovered == r.intact_sent


def test_framing_errors_stay_within_the_checksum_residual():
    r = run_corrupted(10_000, seed=13, ops=FRAMING_OPS)
    assert r.exceptions == 0
    assert r.bad_accepted / r.corrupted_sent < 1e-3
    assert r.intact_recovered >= 0.999 * r.intact_sent


def test_every_field_decoder_survives_random_data():
    assert fuzz_field_decoders(5_000, seed=14) == 0
