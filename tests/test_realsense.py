"""The D455's pure parts on synthetic arrays: depth to metres, frameset to messages, extrinsics from
librealsense's column-major layout, the IMU axes into FLU, gyro/accel merging, device time mapping."""

import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from actors.messages import DepthFrame, StereoFrame
from actors.realsense import actor as rs_actor
from actors.realsense.convert import (
    DeviceClockMapper,
    bin_mean,
    bin_nearest,
    binned_intrinsics,
    body_from_imu_rotation,
    depth_to_metres,
    extrinsic_matrix,
    intrinsics_from_rs,
    invert_transform,
    video_messages,
)
from actors.realsense.imu_merge import ImuMerger

FORWARD = np.array([[0, 0, 1, 0.12], [-1, 0, 0, 0], [0, -1, 0, 0.02], [0, 0, 0, 1]], float)
MS = 1_000_000


def test_depth_counts_to_metres_with_invalid_and_far_pixels_zero():
    z = np.array([[0, 1000, 4000], [65535, 1, 6000]], np.uint16)
    d = depth_to_metres(z, 0.001, 5.0)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, [[0, 1.0, 4.0], [0, 0.001, 0]], atol=1e-6)
    with pytest.raises(ValueError, match="uint16"):
        depth_to_metres(z.astype(np.float32), 0.001, 5.0)


def test_frameset_to_depth_and_stereo_messages():
    intr = intrinsics_from_rs(8, 6, 400.0, 401.0, 3.9, 2.8, [0, 0, 0, 0, 0])
    z = np.full((6, 8), 2500, np.uint16)
    left = np.arange(48, dtype=np.uint8).reshape(6, 8)
    right = left[:, ::-1].copy()
    depth, stereo = video_messages(77, z, left, right, 0.001, 6.0, intr, 0.095, FORWARD)
    assert isinstance(depth, DepthFrame) and isinstance(stereo, StereoFrame)
    assert depth.stamp_ns == stereo.stamp_ns == 77
    np.testing.assert_allclose(depth.depth_m, 2.5)
    assert stereo.left is left and stereo.right is right and stereo.baseline_m == 0.095
    np.testing.assert_array_equal(depth.body_from_camera, FORWARD)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (400.0, 401.0, 3.9, 2.8)
    with pytest.raises(ValueError, match="infrared 2: expected 8x6"):
        video_messages(0, z, left, right[:5], 0.001, 6.0, intr, 0.095, FORWARD)


@settings(max_examples=60, deadline=None)
@given(
    k=st.sampled_from([1, 2, 4]),
    depth=hnp.arrays(np.float32, (9, 13), elements=st.sampled_from([0.0, 0.3, 1.25, 2.0, 5.5])),
)
def test_depth_binning_keeps_each_blocks_nearest_return_against_a_loop(k, depth):
    got = bin_nearest(depth, k)
    assert got.shape == (9 // k, 13 // k) and got.dtype == np.float32
    for i in range(9 // k):
        for j in range(13 // k):
            block = depth[i * k : (i + 1) * k, j * k : (j + 1) * k]
            valid = block[block > 0]
            assert got[i, j] == (valid.min() if valid.size else 0.0)


@settings(max_examples=60, deadline=None)
@given(k=st.sampled_from([1, 2, 4]), img=hnp.arrays(np.uint8, (8, 12)))
def test_infrared_binning_is_the_block_mean(k, img):
    got = bin_mean(img, k)
    want = img.reshape(8 // k, k, 12 // k, k).astype(float).mean(axis=(1, 3))
    assert got.shape == want.shape
    assert np.abs(got.astype(float) - want).max() <= 0.5 + 1e-9  # rounded to the nearest level


@settings(max_examples=60, deadline=None)
@given(
    k=st.sampled_from([2, 4, 8]),
    p=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.0, 1.0), st.floats(0.3, 8.0)),
)
def test_binned_intrinsics_project_a_point_into_its_block(k, p):
    intr = intrinsics_from_rs(640, 480, 383.2, 382.9, 318.4, 241.7, None)
    x, y, z = p
    u, v = intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy
    b = binned_intrinsics(intr, k)
    ub, vb = b.fx * x / z + b.cx, b.fy * y / z + b.cy
    # pixel u covers [u - 0.5, u + 0.5); its block is floor((u + 0.5) / k), whose centre is that index
    assert ub == pytest.approx((u + 0.5) / k - 0.5) and vb == pytest.approx((v + 0.5) / k - 0.5)
    assert (b.width, b.height) == (640 // k, 480 // k)


def test_binned_frameset_has_the_benched_sizes():
    intr = intrinsics_from_rs(640, 480, 383.0, 383.0, 319.5, 239.5, None)
    z = np.full((480, 640), 3000, np.uint16)
    z[:4, :4] = [[0, 0, 0, 0], [0, 2000, 0, 0], [0, 0, 0, 0], [0, 0, 0, 9000]]  # one near return, one far
    ir = np.full((480, 640), 90, np.uint8)
    depth, stereo = video_messages(5, z, ir, ir, 0.001, 6.0, intr, 0.095, FORWARD, 2, 4)
    assert depth.depth_m.shape == (120, 160) and stereo.left.shape == stereo.right.shape == (240, 320)
    assert depth.depth_m[0, 0] == pytest.approx(2.0) and depth.depth_m[1, 1] == pytest.approx(3.0)
    assert (depth.intrinsics.width, stereo.intrinsics.width) == (160, 320)
    assert stereo.intrinsics.fx == pytest.approx(191.5) and depth.intrinsics.cx == pytest.approx(79.5)


def test_extrinsics_column_major_and_inverse():
    # A rotation of +90 degrees about z, stored column-major as librealsense does.
    r = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    t = extrinsic_matrix(r.T.ravel(), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(t[:3, :3], r)
    p = np.array([1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(t @ p, [0.1, 1.2, 0.3, 1.0])
    np.testing.assert_allclose(invert_transform(t) @ t, np.eye(4), atol=1e-12)


def test_imu_axes_forward_mount_at_rest_read_plus_g_up_in_flu():
    # Camera upright and looking forward: librealsense's accel reads about -9.81 on its y (down) axis,
    # a yaw-left turn is a rotation about the camera's -y.
    rot = body_from_imu_rotation(FORWARD, np.eye(4))
    np.testing.assert_allclose(rot @ [0.0, -9.81, 0.0], [0, 0, 9.81], atol=1e-12)
    np.testing.assert_allclose(rot @ [0.0, -0.5, 0.0], [0, 0, 0.5], atol=1e-12)  # yaw rate left
    np.testing.assert_allclose(rot @ [0.0, 0.0, 1.0], [1, 0, 0], atol=1e-12)  # roll about forward


def test_merger_interpolates_accel_to_gyro_stamps_in_body_frame():
    body = np.eye(4)
    body[:3, :3] = body_from_imu_rotation(FORWARD, np.eye(4))
    m = ImuMerger(body)
    out = []
    # accel at 250 Hz with a ramp on the camera's z; gyro at 400 Hz, starting before the first accel.
    accel_t = np.arange(0, 100 * MS, 4 * MS)
    gyro_t = np.arange(-5 * MS, 100 * MS, int(2.5 * MS))
    events = [(t, "a") for t in accel_t] + [(t, "g") for t in gyro_t]
    for t, kind in sorted(events, key=lambda e: (e[0], e[1] == "g")):
        if kind == "a":
            out += m.add_accel(int(t), [0.0, -9.81, t / 1e9])  # z ramps 1 m/s^2 per second
        else:
            out += m.add_gyro(int(t), [0.0, 0.0, 0.2])
    stamps = np.array([s.stamp_ns for s in out])
    assert m.dropped_gyro == 2  # the two gyro samples before the first accel
    np.testing.assert_array_equal(stamps, gyro_t[(gyro_t >= 0) & (gyro_t <= accel_t[-1])])
    for s in out:
        # camera z (forward) is body x: the interpolated ramp value at the gyro stamp
        np.testing.assert_allclose(s.accel_mps2, [s.stamp_ns / 1e9, 0.0, 9.81], atol=1e-9)
        np.testing.assert_allclose(s.gyro_rps, [0.2, 0.0, 0.0], atol=1e-12)


def test_device_clock_mapper_takes_the_least_delayed_offset():
    rng = np.random.default_rng(0)
    mapper = DeviceClockMapper(window=100)
    true_offset = 5_000 * MS
    mapped = []
    for k in range(300):
        dev = k * 2 * MS
        arrival = dev + true_offset + int(rng.uniform(0.2, 3.0) * MS)
        mapped.append(mapper.map(dev, arrival) - dev)
    assert abs(mapper.offset_ns - true_offset) < 0.3 * MS
    assert all(m <= true_offset + 3 * MS for m in mapped)


def test_missing_pyrealsense2_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    with pytest.raises(RuntimeError, match=r"pip install 'canopy\[realsense\]'"):
        rs_actor.require_pyrealsense2()
    actor = rs_actor.D455Actor("d455", body_from_camera=FORWARD)
    with pytest.raises(RuntimeError, match="cameras.d455.enabled = false"):
        actor._start()
