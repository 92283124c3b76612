"""The VLP-16 codec against the manual's layout: packets built field by field with struct
(tests/lidar/vlp16_manual.py), our encoder's bytes, malformed and foreign packets, sweeps."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from common.errors import LidarError
from services.protocols.velodyne import (
    Calibration,
    PacketClock,
    SweepAssembler,
    encode_firings,
    encode_packet,
    packet_points,
    parse_packet,
)
from tests.lidar.vlp16_manual import (
    MANUAL_ELEVATION_DEG,
    MANUAL_VERTICAL_CORRECTION_MM,
    build_packet,
    record_time_us,
    second_sequence_azimuth,
)


def _fields(seed: int = 0, az0: int = 1000, step: int = 40):
    rng = np.random.default_rng(seed)
    az = [(az0 + step * b) % 36000 for b in range(12)]
    dist = rng.integers(0, 50000, size=(12, 32))
    dist[rng.random((12, 32)) < 0.1] = 0
    refl = rng.integers(0, 256, size=(12, 32))
    return az, dist, refl


def _manual(az, dist, refl, ts=123_456_789, **kw) -> bytes:
    blocks = [(az[b], [(int(dist[b, k]), int(refl[b, k])) for k in range(32)])
              for b in range(12)]
    return build_packet(blocks, ts, **kw)


def test_a_manual_packet_decodes_field_by_field() -> None:
    az, dist, refl = _fields()
    pkt = parse_packet(_manual(az, dist, refl))
    assert pkt.timestamp_us == 123_456_789 and pkt.return_mode == 0x37
    assert pkt.product_id == 0x22 and not pkt.dual
    assert pkt.azimuth_counts.tolist() == az
    assert np.array_equal(pkt.distance_counts, dist)
    assert np.array_equal(pkt.reflectivity, refl)
    pp = packet_points(pkt)
    for b in range(12):
        for k in (0, 5, 15, 16, 21, 31):
            i = b * 32 + k
            assert pp.laser[i] == k % 16
            assert pp.time_us[i] == pytest.approx(record_time_us(b, k), abs=1e-9)
            assert pp.distance_m[i] == pytest.approx(dist[b, k] * 0.002)
            assert pp.valid[i] == (dist[b, k] > 0)
            assert pp.reflectivity[i] == refl[b, k]
    # The second sequence of every block lies half way to the next block (the last block
    # takes the gap before it).
    for b in range(12):
        nxt = az[b + 1] if b < 11 else az[11] + (az[11] - az[10])
        want = second_sequence_azimuth(az[b], nxt) / 100.0
        assert pp.azimuth_deg[b * 32 + 16] == pytest.approx(want, abs=1e-9)
        assert pp.azimuth_deg[b * 32] == pytest.approx(az[b] / 100.0, abs=1e-9)


def test_points_follow_the_manual_angles_in_the_flu_frame() -> None:
    # Every laser at 10 m, block azimuth 90 deg (clockwise: to the right, -y in FLU).
    dist = np.full((12, 32), 5000)
    az = [9000 + 40 * b for b in range(12)]
    pp = packet_points(parse_packet(_manual(az, dist, np.zeros((12, 32), int))))
    for laser in range(16):
        w = math.radians(MANUAL_ELEVATION_DEG[laser])
        a = math.radians(pp.azimuth_deg[laser])
        dz = MANUAL_VERTICAL_CORRECTION_MM[laser] * 1e-3
        assert pp.xyz[laser] == pytest.approx(
            [10 * math.cos(w) * math.cos(a), -10 * math.cos(w) * math.sin(a),
             10 * math.sin(w) + dz], abs=1e-9)
    assert pp.xyz[0, 1] < -9.0 and abs(pp.xyz[0, 0]) < 0.05
    # Laser j of a sequence fires j * 2.304 us later: its azimuth is that much further on.
    gap = 40 / 100.0
    assert pp.azimuth_deg[15] - pp.azimuth_deg[0] == pytest.approx(gap * 15 * 2.304 / 110.592)
    # Rings rank the lasers by elevation: laser 0 (-15) ring 0, laser 1 (+1) ring 8.
    assert pp.ring[:4].tolist() == [0, 8, 1, 9]


def test_the_azimuth_interpolation_wraps_at_a_full_turn() -> None:
    az = [(35960 + 20 * b) % 36000 for b in range(12)]  # 359.6, 359.8, 0.0, ...
    pp = packet_points(parse_packet(_manual(az, np.full((12, 32), 100), np.zeros((12, 32), int))))
    assert pp.azimuth_deg[32 + 16] == pytest.approx(359.9)
    assert pp.azimuth_deg[64] == pytest.approx(0.0)
    assert (pp.azimuth_deg >= 0).all() and (pp.azimuth_deg < 360).all()


def test_our_encoder_writes_the_manual_bytes() -> None:
    az, dist, refl = _fields(1)
    assert encode_packet(az, dist, refl, 987_654) == _manual(az, dist, refl, ts=987_654)
    assert encode_packet(az, dist, refl, 5, return_mode=0x38) == _manual(
        az, dist, refl, ts=5, return_mode=0x38)


def test_encode_firings_puts_two_sequences_in_a_block() -> None:
    f = 48
    azd = np.arange(f) * 0.2
    rng = np.random.default_rng(2)
    d = rng.uniform(0.5, 100.0, size=(f, 16))
    pk = encode_firings(azd, d, 1000.0, 55.296)
    assert len(pk) == 2 and all(len(p) == 1206 for p in pk)
    p1 = parse_packet(pk[1])
    assert p1.timestamp_us == round(1000.0 + 24 * 55.296)
    assert p1.azimuth_counts.tolist() == [round(100 * 0.2 * (24 + 2 * b)) for b in range(12)]
    assert np.allclose(p1.distance_counts[0, :16] * 0.002, d[24], atol=0.001)
    assert np.allclose(p1.distance_counts[0, 16:] * 0.002, d[25], atol=0.001)
    with pytest.raises(LidarError, match="multiple of 24"):
        encode_firings(azd[:30], d[:30], 0.0, 55.296)


def test_dual_return_blocks_share_their_firings() -> None:
    az, dist, refl = _fields(3)
    az = [az[2 * (b // 2)] for b in range(12)]
    pp = packet_points(parse_packet(_manual(az, dist, refl, return_mode=0x39)))
    for b in range(12):
        assert pp.time_us[b * 32 + 17] == pytest.approx(record_time_us(b, 17, dual=True))
    assert np.array_equal(pp.time_us[:32], pp.time_us[32:64])
    assert pp.last_return[:32].all() and not pp.last_return[32:64].any()


GOOD = _manual(*_fields(4))


def _with(offset: int, value: bytes) -> bytes:
    return GOOD[:offset] + value + GOOD[offset + len(value):]


BAD = {
    "truncated": (GOOD[:1205], "length", "truncated VLP-16 packet: 1205 bytes"),
    "header only": (GOOD[:42], "length", "truncated"),
    "empty": (b"", "length", "0 bytes"),
    "oversized": (GOOD + b"\x00", "length", "oversized VLP-16 packet: 1207 bytes"),
    "position packet": (b"\x00" * 512, "length", "512 bytes"),
    "bad flag": (_with(5 * 100, b"\xff\xdd"), "flag", "block 5 starts with ff dd"),
    "HDL-32E": (_with(1205, b"\x21"), "product", "HDL-32E (product id 0x21)"),
    "VLP-32C": (_with(1205, b"\x28"), "product", "VLP-32C (product id 0x28)"),
    "unknown product": (_with(1205, b"\x99"), "product", "unknown product"),
    "return mode": (_with(1204, b"\x00"), "return_mode", "return mode 0x00"),
    "azimuth": (_with(3 * 100 + 2, (36000).to_bytes(2, "little")), "azimuth",
                "block 3 azimuth 36000"),
    "timestamp": (_with(1200, (3_600_000_000).to_bytes(4, "little")), "timestamp",
                  "past one hour"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_malformed_and_foreign_packets_are_refused_with_a_reason(name: str) -> None:
    data, reason, text = BAD[name]
    with pytest.raises(LidarError, match=re.escape(text)) as info:
        parse_packet(data)
    assert info.value.reason == reason


def test_a_good_packet_parses() -> None:
    assert parse_packet(GOOD).timestamp_us == 123_456_789


def test_calibration_is_checked() -> None:
    with pytest.raises(LidarError, match="16 finite"):
        Calibration(elevation_deg=np.zeros(15))


# --------------------------------------------------------------------------- sweeps


def _stream(turns: float, az0: float = 0.0, rate_hz: float = 10.0, t0: float = 50.0,
            miss_every: int = 0) -> tuple[list[bytes], float, float]:
    seq_s = 1.0 / rate_hz / 1800
    f = round(turns * 1800) // 24 * 24
    az = az0 + np.arange(f) * 0.2
    d = np.full((f, 16), 12.0)
    if miss_every:
        d[::miss_every, 3] = 0.0
    return encode_firings(az, d, t0 * 1e6, seq_s * 1e6), seq_s, t0


def _assemble(pk: list[bytes], seq_s: float, t0: float, asm: SweepAssembler):
    out = []
    for i, p in enumerate(pk):
        out += asm.add(parse_packet(p), t0 + i * 24 * seq_s)
    return out


def test_sweeps_cut_at_the_wrap_with_times_from_their_last_firing() -> None:
    pk, seq_s, t0 = _stream(3.5, az0=90.0)
    asm = SweepAssembler()
    out = _assemble(pk, seq_s, t0, asm)
    # Starts at 90 deg: the first sweep (3/4 turn) is incomplete; then two whole turns.
    assert [s.complete for s in out] == [False, True, True]
    assert len(out[0].points) == 1350 * 16
    for s in out[1:]:
        assert len(s.points) == 1800 * 16 and s.returns == 1800 * 16
        assert s.times_s.max() == 0.0
        # Last firing of the turn is laser 15 of sequence 1799; first is laser 0 of seq 0.
        span = 1799 * seq_s + 15 * 2.304e-6
        assert s.times_s.min() == pytest.approx(-span, abs=2e-6)
        az = np.degrees(np.arctan2(-s.points[:, 1], s.points[:, 0])) % 360
        assert az[0] < 0.1 and az[-16] > 359.7
    assert out[2].stamp_s - out[1].stamp_s == pytest.approx(0.1, abs=1e-5)
    # Stamp = the sweep's last firing: sequence (1800 + 1350 + 1799), laser 15.
    assert out[1].stamp_s == pytest.approx(t0 + (1350 + 1799) * seq_s + 15 * 2.304e-6,
                                           abs=2e-6)
    rest = asm.flush()
    assert len(rest) == 1 and not rest[0].complete


def test_no_returns_become_max_range_rays_or_are_dropped() -> None:
    pk, seq_s, t0 = _stream(2.0, miss_every=10)
    a = _assemble(pk, seq_s, t0, SweepAssembler(max_range_m=30.0))[0]
    assert a.complete and len(a.points) == 28800 and a.returns == 28800 - 180
    far = np.linalg.norm(a.points, axis=1) >= 30.0
    assert far.sum() == 180
    b = _assemble(pk, seq_s, t0, SweepAssembler(no_return_points=False))[0]
    assert len(b.points) == 28800 - 180


def _lossy(lost: range) -> list:
    pk, seq_s, t0 = _stream(3.0)
    asm = SweepAssembler()
    out = []
    for i, p in enumerate(pk):
        if i not in lost:
            out += asm.add(parse_packet(p), t0 + i * 24 * seq_s)
    return out


def test_lost_packets_are_counted_in_the_sweep() -> None:
    out = _lossy(range(90, 95))  # five packets of the second turn
    assert [s.complete for s in out] == [True, True]
    assert len(out[1].points) == (75 - 5) * 24 * 16
    assert out[1].missing_s == pytest.approx(5 * 24 / 18000, rel=1e-3)
    assert out[0].missing_s == 0.0


def test_a_long_gap_in_the_stream_cuts_the_sweep_short() -> None:
    out = _lossy(range(90, 140))  # 67 ms lost, more than max_gap_s
    # The turn in progress ends at the gap, the rest of the next one (from mid-turn) at the
    # wrap: both incomplete.
    assert [s.complete for s in out] == [True, False, False]
    assert len(out[1].points) == 15 * 24 * 16 and out[2].packets == 10


def test_the_sensor_clock_resolves_the_hour_nearest_now() -> None:
    c = PacketClock("sensor")
    now = 7 * 3600 + 12.0
    assert c.resolve(11_900_000, now) == pytest.approx(7 * 3600 + 11.9)
    # Just before the hour on the sensor, just after on the host.
    assert c.resolve(3_599_990_000, now) == pytest.approx(7 * 3600 - 0.01)


def test_the_host_clock_follows_the_latency_floor_and_resyncs() -> None:
    c = PacketClock("host", resync_s=0.5)
    assert c.resolve(1_000_000, 100.02) == pytest.approx(100.02)
    assert c.resolve(1_100_000, 100.12) == pytest.approx(100.12)
    assert c.resolve(1_200_000, 100.215) == pytest.approx(100.215)  # less latency: adopt it
    assert c.resolve(1_300_000, 100.35) == pytest.approx(100.315)
    # Across the sensor's hour.
    d = PacketClock("host")
    d.resolve(3_599_900_000, 10.0)
    assert d.resolve(50_000, 10.15) == pytest.approx(10.15)
    # A jump (sensor rebooted) re-anchors.
    assert c.resolve(9_000_000, 101.0) == pytest.approx(101.0) and c.resyncs == 1


def _dual_stream(turns: int = 2) -> list[bytes]:
    # Pairs of blocks share their azimuth (and firings): last return, then strongest.
    packets = []
    az = 0
    for _ in range(turns * 1800 // 12):
        blocks = []
        for _ in range(6):
            last = [(5000, 10)] * 32
            strongest = [(4000, 200)] * 32
            blocks += [(az, last), (az, strongest)]
            az = (az + 40) % 36000
        packets.append(build_packet(blocks, 0, return_mode=0x39))
    return packets


@pytest.mark.parametrize(("keep", "ranges"), [("last", {10.0}), ("strongest", {8.0}),
                                              ("both", {8.0, 10.0})])
def test_dual_return_sweeps_keep_the_returns_asked_for(keep: str, ranges: set) -> None:
    asm = SweepAssembler(dual_return=keep)  # type: ignore[arg-type]
    out = []
    seq_s = 110.592e-6  # a pair of blocks (two sequences) every 110.592 us
    for i, p in enumerate(_dual_stream()):
        out += asm.add(parse_packet(p), 1.0 + i * 6 * seq_s)
    assert len(out) == 1 and out[0].complete
    s = out[0]
    assert len(s.points) == 1800 * 16 * (2 if keep == "both" else 1)
    r = np.linalg.norm(s.points, axis=1)
    assert {round(float(x), 1) for x in np.unique(np.round(r, 1))} == ranges
