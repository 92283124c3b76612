"""A driver's scan has no sensor pose: it crosses the wire as such, is still required to be
stated, and the mapper refuses it (it maps SLAM's posed ``scan/deskewed``)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from common.codec import decode, encode
from common.messages import Scan
from services.mapper.mapper import Mapper
from services.mapper.params import Params


def _scan(**kw: object) -> Scan:
    pts = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.5]], np.float32)
    return Scan(stamp=1.0, points=pts, times_s=np.array([-0.05, 0.0], np.float32),
                sensor_model="vlp16", max_range_m=100.0, **kw)


def test_a_poseless_scan_round_trips() -> None:
    s = _scan(sensor_pose=None, rings=np.array([0, 8], np.uint8))
    back = decode(encode(s), Scan)
    assert back == s and back.sensor_pose is None


def test_the_pose_must_still_be_stated() -> None:
    with pytest.raises(ValidationError, match="sensor_pose"):
        _scan()


def test_the_mapper_refuses_a_scan_without_a_pose(caplog) -> None:
    m = Mapper(Params())
    with caplog.at_level("WARNING"):
        assert not m.handle_scan(_scan(sensor_pose=None))
    assert m.rejected == {"no_pose": 1} and m.scans_inserted == 0
    assert "scan/deskewed" in caplog.text
