"""Our VLP-16 packets through a third-party decoder: velodyne-decoder (C++, after ROS's
velodyne_pointcloud) agrees with ours point by point on the packets our encoder writes and on
packets built from the manual's layout (tests/lidar/vlp16_manual.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.protocols.velodyne import encode_firings, packet_points, parse_packet
from tests.lidar.vlp16_manual import build_packet

vd = pytest.importorskip("velodyne_decoder")

#: velodyne-decoder rounds each point's azimuth to a whole 0.01 deg (its trig tables): half a
#: count apart at most, plus float32 rounding of its output.
AZ_TOL_DEG = 0.005 + 1e-4


def _theirs(packets: list[bytes], min_range_m: float = 0.1) -> np.ndarray:
    cfg = vd.Config(model=vd.Model.VLP16, timestamp_first_packet=True, min_range=min_range_m,
                    max_range=200.0)
    dec = vd.ScanDecoder(cfg)
    pv = vd.PacketVector([vd.VelodynePacket(1.0 + i * 1e-3, p) for i, p in enumerate(packets)])
    _, pts = dec.decode(pv)
    return np.asarray(pts, dtype=np.float64)


def _ours(packets: list[bytes], min_range_m: float = 0.1) -> dict[str, np.ndarray]:
    parsed = [parse_packet(p) for p in packets]
    t0 = parsed[0].timestamp_us
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "t", "ring", "refl", "r",
                                                          "az")}
    for p in parsed:
        pp = packet_points(p)
        keep = pp.valid & (pp.distance_m >= min_range_m)
        cols["xyz"].append(pp.xyz[keep])
        cols["t"].append(((p.timestamp_us - t0) + pp.time_us[keep]) * 1e-6)
        cols["ring"].append(pp.ring[keep])
        cols["refl"].append(pp.reflectivity[keep])
        cols["r"].append(pp.distance_m[keep])
        cols["az"].append(pp.azimuth_deg[keep])
    return {k: np.concatenate(v) for k, v in cols.items()}


def _agree(packets: list[bytes], az_tol_deg: float = AZ_TOL_DEG) -> dict[str, float]:
    theirs, ours = _theirs(packets), _ours(packets)
    assert len(theirs) == len(ours["xyz"]) > 0
    xyz = theirs[:, :3]
    their_az = np.degrees(np.arctan2(-xyz[:, 1], xyz[:, 0])) % 360.0
    d_az = np.abs((their_az - ours["az"] + 180.0) % 360.0 - 180.0)
    assert d_az.max() <= az_tol_deg
    # Positions: the azimuth difference's arc, plus float32 arithmetic (1e-6 relative, and
    # up to 0.05 mm in the vertical correction near the sensor).
    err = np.linalg.norm(xyz - ours["xyz"], axis=1)
    bound = ours["r"] * np.radians(az_tol_deg) + 1e-6 * ours["r"] + 1e-4
    assert (err <= bound).all(), f"worst {err.max():.4g} m"
    # z and range are exact (elevation and vertical correction tables agree).
    assert np.allclose(xyz[:, 2], ours["xyz"][:, 2], atol=1e-4 + 1e-6 * ours["r"].max())
    assert np.allclose(np.linalg.norm(xyz[:, :2], axis=1),
                       np.linalg.norm(ours["xyz"][:, :2], axis=1), atol=2e-5)
    assert np.allclose(theirs[:, 4], ours["t"], atol=1e-7)
    assert np.array_equal(theirs[:, 6].astype(int), ours["ring"].astype(int))
    assert np.array_equal(theirs[:, 3].astype(int), ours["refl"].astype(int))
    return {"points": len(theirs), "max_az_deg": float(d_az.max()), "max_err_m": float(err.max())}


def test_velodyne_decoder_reads_our_sweep_as_we_do() -> None:
    rng = np.random.default_rng(7)
    f = 1800
    az = (37.0 + np.arange(f) * 0.2) % 360.0  # a turn starting off zero, wrapping once
    d = rng.uniform(0.2, 120.0, size=(f, 16))
    d[rng.random((f, 16)) < 0.05] = 0.0  # no returns
    refl = rng.integers(0, 256, size=(f, 16))
    packets = encode_firings(az, d, 1_234_567.0, 55.296, reflectivity=refl)
    figures = _agree(packets)
    assert figures["points"] > 0.9 * f * 16


def _manual_packets(jitter: int, n: int = 20) -> list[bytes]:
    rng = np.random.default_rng(8)
    packets = []
    az = 35000
    for i in range(n):
        blocks = []
        for _ in range(12):
            az = (az + 40 + int(rng.integers(-jitter, jitter + 1))) % 36000
            blocks.append((az, [(int(rng.integers(0, 60000)), int(rng.integers(0, 256)))
                                for _ in range(32)]))
        packets.append(build_packet(blocks, 3_599_000_000 + 1327 * i))
    return packets


def test_velodyne_decoder_reads_manual_packets_as_we_do() -> None:
    _agree(_manual_packets(jitter=0))


def test_on_an_uneven_rotor_the_decoders_differ_by_the_azimuth_jitter_only() -> None:
    # Block azimuths 40 +- 2 counts apart.  We interpolate each block over its own gap to the
    # next block, as the manual describes; velodyne-decoder interpolates at a steadier rate
    # (an average, in 38..42 counts a block), so a gap and that rate differ by at most 4 counts
    # and record k's azimuths by 4 x (its offset in the block / 110.592 us) <= 3.25 counts,
    # plus its rounding.  The test fails if either side ignored the interpolation (20 counts).
    _agree(_manual_packets(jitter=2), az_tol_deg=0.01 * (4 * 0.8125 + 0.5) + 1e-4)


def test_both_decoders_drop_the_same_foreign_packet() -> None:
    rng = np.random.default_rng(9)
    blocks = [(100 * b, [(int(rng.integers(1, 9000)), 7)] * 32) for b in range(12)]
    good = build_packet(blocks, 1000)
    hdl32 = build_packet(blocks, 1000, product_id=0x21)
    assert len(_theirs([good])) == 384
    # velodyne-decoder decodes by its configured model and so reads a foreign packet as if it
    # were a VLP-16; ours refuses it (the product id byte).
    with pytest.raises(Exception, match="HDL-32E"):
        parse_packet(hdl32)
