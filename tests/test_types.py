"""Shared data types: a depth frame of millimetres or float metres converts when used and pickles
as it came."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from evproc.types import DepthFrame


def test_depth_frame_of_millimetres_converts_when_used():
    mm = np.array([[0, 1000], [2500, 65535]], dtype=np.uint16)
    frame = DepthFrame.from_millimetres(7, "depth_optical", mm)
    assert "shape=(2, 2)" in repr(frame)
    sent = pickle.dumps(frame, protocol=5)
    full = DepthFrame.from_millimetres(0, "d", np.ones((180, 240), np.uint16))
    assert len(pickle.dumps(full)) < 0.55 * len(pickle.dumps(DepthFrame(0, "d", full.depth_m)))  # half the bytes
    for f in (frame, pickle.loads(sent)):  # the same metres here and after the trip
        assert (f.t_ns, f.frame_id) == (7, "depth_optical")
        assert f.depth_m.dtype == np.float32
        np.testing.assert_array_equal(f.depth_m, np.array([[np.nan, 1.0], [2.5, 65.535]], np.float32))
    used = pickle.loads(pickle.dumps(frame, protocol=5))  # still the millimetres once converted
    np.testing.assert_array_equal(used.depth_m, frame.depth_m)
    assert frame.depth_m is frame.depth_m  # converted once
    with pytest.raises(AttributeError):
        frame.t_ns = 8  # read-only, like the dataclasses beside it


def test_depth_frame_of_metres_is_kept_as_given():
    d = np.full((3, 4), 2.0, np.float32)
    frame = DepthFrame(t_ns=1, frame_id="d", depth_m=d)
    assert frame.depth_m is d
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(frame)).depth_m, d)


@pytest.mark.parametrize("order", ["<", ">"])
def test_depth_frame_of_float_metres_converts_when_used(order):
    raw = np.array([[0.0, 1.5], [-2.0, np.inf], [np.nan, 3.25]], dtype=order + "f4")
    raw.flags.writeable = False  # as a view of a message is
    frame = DepthFrame.from_metres(3, "d", raw)
    assert frame.shape == (3, 2) and frame._depth_m is None  # the shape without converting
    for f in (pickle.loads(pickle.dumps(frame, protocol=5)), frame):
        depth = f.depth_m
        assert depth.dtype == np.float32 and depth.dtype.isnative and not depth.flags.writeable
        np.testing.assert_array_equal(depth, np.array([[np.nan, 1.5], [np.nan, np.nan], [np.nan, 3.25]], np.float32))
    assert frame.depth_m is frame.depth_m  # converted once
    sent = pickle.loads(pickle.dumps(frame, protocol=5))._image  # still the image as it came
    assert sent.dtype == raw.dtype
    np.testing.assert_array_equal(sent, raw)
    with pytest.raises(ValueError, match="float32"):
        DepthFrame.from_metres(0, "d", np.zeros((2, 2)))  # float64
    with pytest.raises(ValueError, match="uint16"):
        DepthFrame.from_millimetres(0, "d", np.zeros(4, np.uint16))  # not 2-D
