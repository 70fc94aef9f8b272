"""A flight log read for counting: from a closed log each frame's image is read back when asked for (a
long flight never holds its images in memory); a log cut short (no chunk index) keeps them."""

from __future__ import annotations

import json

import numpy as np

from actors.messages import CameraIntrinsics, Detections, Odometry, RgbFrame
from actors.mission import CameraSettings, Mission, MissionTree
from actors.reconstruction.count import DEFAULT_FRUIT_RADIUS_M, CountConfig, fruit_radius
from actors.reconstruction.flight_log import load_flight_log
from actors.reconstruction.post_flight import count_dir_for
from actors.recorder.mcap_writer import McapLogWriter
from actors.recorder.views import ImageOptions

INTR = CameraIntrinsics.from_fov(64, 48, 90.0)


def _write(path, n=12, close=True, metadata=None):
    rng = np.random.default_rng(0)
    images = []
    writer = McapLogWriter(path, chunk_s=0.25, images=ImageOptions("png"), metadata=metadata)
    for k in range(n):
        stamp = (k + 1) * 100_000_000
        img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        images.append(img)
        for cam in ("left", "right"):  # two cameras with the same stamps: matched by camera too
            writer.write("/rgb", RgbFrame(stamp, cam, img if cam == "left" else 255 - img, INTR), stamp)
        writer.write(
            "/odometry",
            Odometry(stamp, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3)),
            stamp,
        )
        det = Detections(
            stamp, "left", np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32)
        )
        writer.write("/detections", det, stamp)
    if close:
        writer.close()
    else:
        writer.commit()  # on disk, but no footer or index: as a power cut leaves it
    return images


def _holds_array(load) -> bool:
    """Whether a frame's loader keeps pixels (in its closure or its default arguments)."""
    held = [c.cell_contents for c in (load.__closure__ or ())] + list(load.__defaults__ or ())
    return any(isinstance(v, np.ndarray) for v in held)


def test_frames_of_a_closed_log_are_read_back_one_at_a_time(tmp_path):
    log = tmp_path / "flight.mcap"
    images = _write(log)
    flight = load_flight_log(log)
    assert len(flight.frames) == 24 and len(flight.detections) == 12 and len(flight.odometry) == 12
    assert not any(_holds_array(f.load) for f in flight.frames)
    for f in flight.frames:
        k = f.stamp_ns // 100_000_000 - 1
        want = images[k] if f.camera == "left" else 255 - images[k]
        assert np.array_equal(f.image(), want)


def test_a_log_cut_short_keeps_its_images(tmp_path):
    log = tmp_path / "cut.mcap"
    images = _write(log, close=False)
    flight = load_flight_log(log)
    left = [f for f in flight.frames if f.camera == "left"]
    assert left and all(_holds_array(f.load) for f in left)
    assert np.array_equal(left[0].image(), images[0])


def test_the_count_goes_beside_the_log(tmp_path):
    assert (
        count_dir_for(tmp_path / "logs" / "rb5-01-20260101.mcap")
        == tmp_path / "logs" / "rb5-01-20260101.count"
    )


def test_a_closed_log_decodes_each_frame_once_in_one_pass(tmp_path, monkeypatch):
    """Reading the log decodes no image; `images` reads the asked-for frames in one pass, each decoded
    once and equal to what the frame's own loader reads back."""
    from actors.recorder import codec

    log = tmp_path / "flight.mcap"
    images = _write(log)
    decoded = []
    real = codec.decode_image
    monkeypatch.setattr(codec, "decode_image", lambda *a, **k: decoded.append(1) or real(*a, **k))
    flight = load_flight_log(log)
    assert not decoded
    got = {(f.camera, f.stamp_ns): rgb for f, rgb in flight.images()}
    assert len(decoded) == len(flight.frames) == len(got) == 24
    for (camera, stamp), rgb in got.items():
        k = stamp // 100_000_000 - 1
        assert np.array_equal(rgb, images[k] if camera == "left" else 255 - images[k])
    some = flight.frames[3::7]
    decoded.clear()
    assert sorted((f.camera, f.stamp_ns) for f, _ in flight.images(some)) == sorted(
        (f.camera, f.stamp_ns) for f in some
    )
    assert len(decoded) == len(some)


def test_the_count_takes_the_fruit_size_the_logged_mission_names(tmp_path):
    cam = CameraSettings("left", 90.0, 65.0, 64, 48, 5.0, tuple(tuple(r) for r in np.eye(4)))
    mission = Mission(
        waypoints_m=np.array([[0.0, 0.0, 2.0], [4.0, 0.0, 2.0]]), height_m=2.0, rig="front", cameras=[cam],
        trees=[MissionTree(0, 0, 0, (2.0, 2.0))], fruit_radius_m=0.035,
    )  # fmt: skip
    _write(tmp_path / "named.mcap", n=2, metadata={"mission": json.dumps(mission.to_dict())})
    _write(tmp_path / "plain.mcap", n=2)
    named, plain = load_flight_log(tmp_path / "named.mcap"), load_flight_log(tmp_path / "plain.mcap")
    assert named.fruit_radius_m == 0.035 and plain.fruit_radius_m is None
    assert fruit_radius(CountConfig(), named) == 0.035  # the mission's, as the demo counts its species
    assert fruit_radius(CountConfig(), plain) == DEFAULT_FRUIT_RADIUS_M
    assert fruit_radius(CountConfig(fruit_radius_m=0.05), named) == 0.05  # an explicit choice wins
