"""The vehicle file: one TOML file per vehicle, validated into typed, frozen dataclasses.

The planner's, controller's and detector's sections are those actors' own config dataclasses, and
`estimator.vio` is the VIO's: their keys, units, ranges and help text are declared once, on the actor's
fields (`runtime.config_schema.setting`), and the same validator checks every section from its type
hints. Every field carries its unit in its name or its setting. Every error names the file, the dotted
key (``cameras.rgb.fx_px``) and what was expected. Defaults describe a Qualcomm RB5 with a RealSense D455
and an RGB camera, talking to PX4 over /dev/ttyHS1 at 921600 baud; see ``configs/rb5.toml``.

Calibration (RGB intrinsics and distortion, the cameras' mounts on the body) has no default: it is
measured per vehicle (``canopy calibrate``). A file without it still validates, and
`VehicleConfig.missing_calibration()` lists what is missing, so that the daemon can refuse to fly.

Secrets never live in this file: the MQTT password and the command token are read from a file or an
environment variable named here (`TelemetrySection.password_file` / `password_env`, ...).
"""

from __future__ import annotations

import math
import os
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from actors.controller.geometric import ControllerConfig
from actors.detector.yolo import DetectorConfig
from actors.estimator.vio import VioConfig
from actors.planner.rappids import PlannerConfig
from actors.recorder.live import LiveConfig
from actors.telemetry.mqtt import parse_broker
from runtime.config_schema import SettingsError, expected, from_table, setting

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 on the vehicle
    import tomli as tomllib

Matrix4 = tuple[tuple[float, float, float, float], ...]


class VehicleConfigError(ValueError):
    """A vehicle file that does not validate; the message names the file, the key and what was expected."""


# ------------------------------------------------------------------------------------- sections

_ENV = {"match": r"^[A-Za-z_][A-Za-z0-9_]*$", "expected": "an environment variable name (letters, digits, _)"}


def _pose(value: Any, key: str) -> Matrix4:
    """A 4x4 rigid transform: rows of [R | t], R a rotation, last row [0, 0, 0, 1]."""
    rows_ok = isinstance(value, list) and len(value) == 4
    if rows_ok:
        for i, row in enumerate(value):
            if not (isinstance(row, list) and len(row) == 4):
                rows_ok = False
                break
            for j, v in enumerate(row):
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise expected(f"{key}[{i}][{j}]", "a finite number", v)
    if not rows_ok:
        raise expected(key, "a 4x4 array of numbers (rows of [R | t], last row [0, 0, 0, 1])", value)
    m = tuple(tuple(float(v) for v in row) for row in value)
    if m[3] != (0.0, 0.0, 0.0, 1.0):
        raise expected(f"{key}[3]", "the last row [0, 0, 0, 1]", value[3])
    r = [row[:3] for row in m[:3]]
    rrt = [[sum(r[i][k] * r[j][k] for k in range(3)) for j in range(3)] for i in range(3)]
    err = max(abs(rrt[i][j] - (1.0 if i == j else 0.0)) for i in range(3) for j in range(3))
    det = (
        r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
    )
    if err > 1e-3 or det < 0:
        raise expected(key, f"a rotation in the upper-left 3x3 (orthonormal, det +1; off by {err:.2g})")
    return m


@dataclass(frozen=True)
class AutopilotSection:
    """The MAVLink link to PX4."""

    device: str = setting("/dev/ttyHS1", "serial device of the flight controller (RB5 UART: /dev/ttyHS1)")
    baud: int = setting(921600, "serial baud rate", unit="bit/s", ge=1200)
    url: str | None = setting(
        None, "overrides device/baud: serial:DEVICE:BAUD, udp:HOST:PORT (send to), udpin:HOST:PORT"
    )
    system_id: int = setting(1, "MAVLink system id of the vehicle (the companion shares it)", ge=1, le=255)
    component_id: int = setting(
        191, "MAVLink component id of the companion (191 onboard computer)", ge=1, le=255
    )
    target_system: int = setting(1, "system id of the flight controller", ge=1, le=255)
    target_component: int = setting(1, "component id of the flight controller (1 autopilot)", ge=1, le=255)
    max_thrust_n: float = setting(30.0, "total thrust at normalised thrust 1.0", unit="N", gt=0)
    heartbeat_timeout_s: float = setting(3.0, "no FC heartbeat for this long: link lost", unit="s", gt=0)
    odometry_to_fc_hz: float = setting(
        30.0, "our estimate to PX4 as ODOMETRY at this rate; 0 off", unit="Hz", ge=0
    )

    @property
    def link_url(self) -> str:
        return self.url if self.url else f"serial:{self.device}:{self.baud}"


@dataclass(frozen=True)
class RgbCameraSection:
    """The RGB camera through OpenCV: exactly one of `device`, `pipeline`, `video_file`."""

    enabled: bool = setting(True, "false: no RGB camera (no detector either)")
    device: int | None = setting(None, "V4L2 device index (/dev/videoN)", ge=0)
    pipeline: str | None = setting(
        None, "a GStreamer pipeline ending in appsink (e.g. qtiqmmfsrc on the RB5)"
    )
    video_file: str | None = setting(None, "a video file played in a loop (tests, bench runs)", kind="path")
    width_px: int = setting(1280, "image width", unit="pixels", ge=16)
    height_px: int = setting(720, "image height", unit="pixels", ge=16)
    rate_hz: float = setting(15.0, "frames published per second", unit="Hz", gt=0, le=120)
    time_offset_s: float = setting(0.0, "added to each frame's arrival time; calibrate measures it", unit="s")
    fx_px: float | None = setting(None, "focal length along x (pixels), from calibration", gt=0)
    fy_px: float | None = setting(None, "focal length along y (pixels), from calibration", gt=0)
    cx_px: float | None = setting(None, "principal point x (pixels), from calibration", ge=0)
    cy_px: float | None = setting(None, "principal point y (pixels), from calibration", ge=0)
    distortion: tuple[float, ...] | None = setting(
        None, "OpenCV distortion k1, k2, p1, p2, k3 (dimensionless), from calibration", lengths=(4, 5, 8)
    )
    body_from_camera: Matrix4 | None = setting(
        None,
        "4x4 pose of the camera (OpenCV axes) in the body (FLU); translation in m",
        parse=_pose,
    )


@dataclass(frozen=True)
class D455Section:
    """The RealSense D455: depth and infrared pair for the planner and the estimator, and its IMU."""

    enabled: bool = setting(True, "false: no D455 (then imu.source must be flight_controller)")
    serial: str = setting("", "serial number of the camera; empty takes the first D455 found")
    width_px: int = setting(
        848,
        "depth and infrared width (pixels): 424, 480, 640, 848 or 1280",
        choices=(424, 480, 640, 848, 1280),
    )
    height_px: int = setting(
        480,
        "depth and infrared height (pixels): 240, 270, 360, 480 or 720",
        choices=(240, 270, 360, 480, 720),
    )
    rate_hz: int = setting(
        30, "depth and infrared frame rate (Hz): 5, 15, 30, 60 or 90", choices=(5, 15, 30, 60, 90)
    )
    gyro_rate_hz: int = setting(400, "gyro rate (Hz): 200 or 400", choices=(200, 400))
    accel_rate_hz: int = setting(250, "accelerometer rate (Hz): 63 or 250", choices=(63, 250))
    emitter: str = setting(
        "off",
        "IR projector: off (clean infrared for VIO; sunlight swamps it outdoors) or on",
        choices=("off", "on"),
    )
    max_depth_m: float = setting(6.0, "depth beyond this is reported invalid (0)", unit="m", gt=0)
    stereo_binning: int = setting(
        1, "infrared pair binned k x k (mean) for the estimator: 1, 2 or 4", choices=(1, 2, 4)
    )
    depth_binning: int = setting(
        1,
        "depth binned k x k (nearest valid return) for the planner: 1, 2, 4 or 8",
        choices=(1, 2, 4, 8),
    )
    body_from_camera: Matrix4 | None = setting(
        None,
        "4x4 pose of the depth / left infrared camera (OpenCV axes) in the body (FLU); m",
        parse=_pose,
    )
    camera_from_imu: Matrix4 | None = setting(
        None,
        "4x4 pose of the D455 IMU in the depth camera; absent: the factory calibration",
        parse=_pose,
    )


@dataclass(frozen=True)
class CamerasSection:
    rgb: RgbCameraSection = setting(default_factory=RgbCameraSection, doc="the RGB camera")
    d455: D455Section = setting(default_factory=D455Section, doc="the RealSense D455")


@dataclass(frozen=True)
class ImuSection:
    source: str = setting(
        "realsense",
        "realsense (the D455's) or flight_controller (HIGHRES_IMU)",
        choices=("realsense", "flight_controller"),
    )
    fc_rate_hz: float = setting(
        200.0, "HIGHRES_IMU rate asked of the flight controller", unit="Hz", gt=0, le=1000
    )
    timesync_period_s: float = setting(
        0.5, "TIMESYNC exchange period mapping FC time to ours", unit="s", gt=0
    )


@dataclass(frozen=True)
class EstimatorSection:
    mode: str = setting("vio", "vio (stereo + IMU) or external (PX4's ODOMETRY)", choices=("vio", "external"))
    odometry_rate_hz: float = setting(100.0, "odometry published at this rate", unit="Hz", gt=0, le=1000)
    initial_yaw_rad: float = setting(
        0.0, "yaw of the body in the world at start (rad); 0 or the mission's origin yaw"
    )
    vio: VioConfig = setting(
        default_factory=VioConfig, doc="the VIO's parameters, with noise, tracker and zupt tables"
    )


@dataclass(frozen=True)
class DetectorSection(DetectorConfig):
    """The detector's own config, and whether it runs at all."""

    enabled: bool = setting(True, "false: no detector onboard")


@dataclass(frozen=True)
class RecorderSection:
    enabled: bool = setting(True, "false: no flight log")
    log_dir: str = setting("/var/lib/canopy/logs", "folder of the MCAP logs (one file per run)", kind="path")
    image_encoding: str = setting(
        "jpeg", "RGB frames as jpeg (small) or png (lossless)", choices=("jpeg", "png")
    )
    jpeg_quality: int = setting(90, "JPEG quality (1..100)", ge=1, le=100)
    stereo_depth: bool = setting(
        False,
        "also record the D455's infrared pair and depth, what `canopy bench onboard LOG` replays "
        "(lossless: about 2 MB/s more at 320x240 and 15 Hz, about ten times that at 848x480 and 30 Hz)",
    )
    min_free_mb: float = setting(
        2048.0, "below this free space images stop; poses and events go on", unit="MB", ge=0
    )
    floor_free_mb: float = setting(128.0, "below this free space recording stops", unit="MB", ge=0)
    chunk_s: float = setting(
        1.0, "longest time a message waits in memory before a chunk is written", unit="s", gt=0
    )


@dataclass(frozen=True)
class TelemetrySection:
    enabled: bool = setting(True, "false: no MQTT telemetry")
    broker: str = setting("127.0.0.1:1883", "the MQTT broker, HOST[:PORT]")
    username: str | None = setting(None, "broker user name")
    password_file: str | None = setting(None, "file holding the broker password (mode 0600)", kind="path")
    password_env: str | None = setting(None, "environment variable holding the broker password", **_ENV)
    tls: bool = setting(False, "TLS to the broker")
    tls_ca_file: str | None = setting(
        None, "CA certificate (PEM) of the broker; absent: the system's", kind="path"
    )
    tls_insecure: bool = setting(False, "skip the broker's host name check (a bare IP with its own CA)")
    command_token_file: str | None = setting(None, "file holding the shared command token", kind="path")
    command_token_env: str | None = setting(
        None, "environment variable holding the shared command token", **_ENV
    )
    state_hz: float = setting(5.0, "state messages per second, 2 to 5", unit="Hz", gt=0, le=10)


@dataclass(frozen=True)
class MissionSection:
    file: str | None = setting(
        None, "mission JSON (canopy.mission/1); absent: nothing flies (dry or calibration runs)", kind="path"
    )


@dataclass(frozen=True)
class DaemonSection:
    land_timeout_s: float = setting(90.0, "on stop, wait this long for landed and disarmed", unit="s", gt=0)
    disarm_timeout_s: float = setting(
        5.0, "on stop on the ground, wait this long for disarmed", unit="s", gt=0
    )
    workers: int = setting(3, "threads for blocking work (camera reads, inference, disk)", ge=1)


def _detector_defaults() -> DetectorSection:
    """The RB5's: the shipped model (relative to the vehicle file), two of its eight cores."""
    return DetectorSection(model_path="models/fruit.onnx", intra_op_threads=2)


@dataclass(frozen=True)
class VehicleConfig:
    """The vehicle file; the planner, controller and detector sections are those actors' own configs."""

    vehicle_id: str = setting(
        "rb5-01",
        "the vehicle's name on MQTT (canopy/<vehicle_id>/...)",
        match=r"^[A-Za-z0-9_-]{1,64}$",
        expected="1 to 64 of A-Z a-z 0-9 _ -",
    )
    autopilot: AutopilotSection = setting(default_factory=AutopilotSection, doc="the MAVLink link to PX4")
    cameras: CamerasSection = setting(
        default_factory=CamerasSection, doc="the cameras", expected="a table with rgb and d455 tables"
    )
    imu: ImuSection = setting(default_factory=ImuSection, doc="where the IMU samples come from")
    estimator: EstimatorSection = setting(default_factory=EstimatorSection, doc="the estimator")
    planner: PlannerConfig = setting(default_factory=PlannerConfig, doc="the local planner")
    controller: ControllerConfig = setting(default_factory=ControllerConfig, doc="the trajectory controller")
    detector: DetectorSection = setting(default_factory=_detector_defaults, doc="the fruit detector")
    recorder: RecorderSection = setting(default_factory=RecorderSection, doc="the flight log")
    foxglove: LiveConfig = setting(default_factory=LiveConfig, doc="the recorder's channels live to Foxglove")
    telemetry: TelemetrySection = setting(default_factory=TelemetrySection, doc="MQTT to the ground station")
    mission: MissionSection = setting(default_factory=MissionSection, doc="the mission flown")
    daemon: DaemonSection = setting(default_factory=DaemonSection, doc="the daemon's stop and threads")
    source: str = field(default="<defaults>", compare=False)  # the file it came from

    def missing_calibration(self) -> list[str]:
        """Dotted keys that must be measured before flying (`canopy calibrate` writes them)."""
        missing = []
        rgb, d455 = self.cameras.rgb, self.cameras.d455
        if rgb.enabled:
            for key in ("fx_px", "fy_px", "cx_px", "cy_px", "distortion", "body_from_camera"):
                if getattr(rgb, key) is None:
                    missing.append(f"cameras.rgb.{key}")
        if d455.enabled and d455.body_from_camera is None:
            missing.append("cameras.d455.body_from_camera")
        return missing

    def resolve(self, path: str | os.PathLike | None) -> Path | None:
        """A path from the file, relative to the file's folder."""
        if path is None:
            return None
        p = Path(os.path.expanduser(path))
        if p.is_absolute() or self.source.startswith("<"):
            return p
        return Path(self.source).parent / p


# ------------------------------------------------------------------------------------- validation

_SECRETS = {
    "telemetry.password": "put it in a file (telemetry.password_file) or an environment variable "
    "(telemetry.password_env)",
    "telemetry.command_token": "put it in a file (telemetry.command_token_file) or an environment variable "
    "(telemetry.command_token_env)",
}
_REFUSED = {k: f"secrets are never kept in the vehicle file; {hint}" for k, hint in _SECRETS.items()}


def config_from_dict(data: dict[str, Any], source: str = "<vehicle>") -> VehicleConfig:
    """Validate a parsed vehicle file; raises `VehicleConfigError` naming the file and the key."""
    try:
        cfg = replace(from_table(VehicleConfig, data, refused=_REFUSED), source=source)
    except SettingsError as exc:
        raise VehicleConfigError(f"{source}: {exc}") from None
    _cross_checks(cfg)
    return cfg


def _cross_checks(cfg: VehicleConfig) -> None:
    """What no single key can say: one camera source, sensors the chosen estimator needs, and so on."""
    src = cfg.source

    def fail(key: str, what: str, value: Any) -> VehicleConfigError:
        return VehicleConfigError(f"{src}: {expected(key, what, value)}")

    rgb = cfg.cameras.rgb
    given = [k for k in ("device", "pipeline", "video_file") if getattr(rgb, k) is not None]
    if rgb.enabled and len(given) > 1:
        raise VehicleConfigError(
            f"{src}: cameras.rgb: expected one of device, pipeline or video_file, got {', '.join(given)}"
        )
    for axis, size in (("cx_px", rgb.width_px), ("cy_px", rgb.height_px)):
        v = getattr(rgb, axis)
        if v is not None and v >= size:
            raise fail(f"cameras.rgb.{axis}", f"a principal point inside the image (< {size} px)", v)
    d455 = cfg.cameras.d455
    if cfg.imu.source == "realsense" and not d455.enabled:
        raise VehicleConfigError(
            f"{src}: imu.source: expected 'flight_controller' when cameras.d455.enabled = false, "
            "got 'realsense'"
        )
    if cfg.estimator.mode == "vio" and not d455.enabled:
        raise VehicleConfigError(
            f"{src}: estimator.mode: 'vio' needs the D455's infrared pair (cameras.d455.enabled = true); "
            "expected 'external' without it"
        )
    if cfg.detector.enabled and not rgb.enabled:
        raise VehicleConfigError(
            f"{src}: detector.enabled: expected false when cameras.rgb.enabled = false (it needs RGB frames)"
        )
    if cfg.recorder.floor_free_mb > cfg.recorder.min_free_mb:
        raise fail(
            "recorder.floor_free_mb",
            f"at most recorder.min_free_mb ({cfg.recorder.min_free_mb})",
            cfg.recorder.floor_free_mb,
        )
    t = cfg.telemetry
    for kind in ("password", "command_token"):
        if getattr(t, f"{kind}_file") is not None and getattr(t, f"{kind}_env") is not None:
            raise VehicleConfigError(
                f"{src}: telemetry.{kind}_file: expected either {kind}_file or {kind}_env, not both"
            )
    if (t.password_file or t.password_env) and t.username is None:
        raise VehicleConfigError(f"{src}: telemetry.username: expected a user name with a password")
    try:
        parse_broker(t.broker)
    except ValueError as exc:
        raise VehicleConfigError(f"{src}: telemetry.broker: {exc}") from None
    url = cfg.autopilot.url
    if url is not None and not re.match(r"^(serial:[^:]+(:\d+)?|udp:[^:]+:\d+|udpin:[^:]+:\d+)$", url):
        raise fail("autopilot.url", "serial:DEVICE[:BAUD], udp:HOST:PORT or udpin:HOST:PORT", url)


def load_vehicle_config(path: str | os.PathLike) -> VehicleConfig:
    """Read and validate a vehicle file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise VehicleConfigError(f"{path}: no such vehicle file") from None
    except OSError as exc:
        raise VehicleConfigError(f"{path}: cannot read the vehicle file: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise VehicleConfigError(f"{path}: not valid TOML: {exc}") from None
    if "vehicle_id" not in data:  # a default name would put two vehicles on one MQTT topic
        raise VehicleConfigError(
            f"{path}: vehicle_id: required (the vehicle's name on MQTT); expected 1 to 64 of A-Z a-z 0-9 _ -"
        )
    return config_from_dict(data, str(path))


# ------------------------------------------------------------------------------------- secrets


def read_secret(cfg: VehicleConfig, kind: str) -> str | None:
    """The telemetry password or command token from its file or environment variable (None: not set up).

    Raises `VehicleConfigError` when a file or variable is named but cannot be read or is empty.
    """
    t = cfg.telemetry
    file, env = getattr(t, f"{kind}_file"), getattr(t, f"{kind}_env")
    if file is not None:
        p = cfg.resolve(file)
        try:
            mode = p.stat().st_mode
            if mode & 0o077:  # a secret others can read is no secret
                raise VehicleConfigError(
                    f"{cfg.source}: telemetry.{kind}_file: {p} is open to group or others "
                    f"(mode {mode & 0o777:04o}); run chmod 600 {p}"
                )
            value = p.read_text().strip()
        except OSError as exc:
            raise VehicleConfigError(
                f"{cfg.source}: telemetry.{kind}_file: cannot read {p}: {exc.strerror}"
            ) from None
        if not value:
            raise VehicleConfigError(f"{cfg.source}: telemetry.{kind}_file: {p} is empty")
        return value
    if env is not None:
        value = os.environ.get(env, "").strip()
        if not value:
            raise VehicleConfigError(
                f"{cfg.source}: telemetry.{kind}_env: environment variable {env} is not set or empty"
            )
        return value
    return None
