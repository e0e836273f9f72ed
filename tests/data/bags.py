"""ROS recordings written by rosbags' own writers from the embedded world: the camera topic carries the world's
frames, the steering topic its steering angles, each at its own rate and timestamps."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

T0_NS = 1_700_000_000 * 10**9  # a recording starts at some wall-clock time, not at 0


@dataclass
class Schedule:
    """When the messages are stamped: camera frames at `camera_hz`, steering at every frame's stamp (exact:
    nearest synchronisation then returns the world's angle) and/or at `steering_hz` with `jitter_ms` (uniform),
    the steering value interpolated linearly in the world's steering between frames. `drop_steering_s`: a
    (start, end) window, in seconds from the first frame, without steering messages. `camera_pause_after`: the
    camera pauses `pause_s` after that frame."""

    camera_hz: float = 15.0
    exact_steering: bool = True
    steering_hz: float = 0.0
    jitter_ms: float = 0.0
    drop_steering_s: tuple[float, float] | None = None
    camera_pause_after: int | None = None
    pause_s: float = 3.0
    seed: int = 0
    log_delay_ns: int = 2_000_000  # the recorder logs each message this long after its header stamp
    extra: dict = field(default_factory=dict)

    def camera_ns(self, n: int) -> np.ndarray:
        times = T0_NS + np.round(np.arange(n) * 1e9 / self.camera_hz).astype(np.int64)
        if self.camera_pause_after is not None:
            times[self.camera_pause_after + 1:] += int(self.pause_s * 1e9)
        return times

    def steering(self, camera_ns: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, values) of the steering messages, sorted by stamp."""
        stamps = [camera_ns] if self.exact_steering else []
        if self.steering_hz:
            rng = np.random.default_rng(self.seed)
            regular = np.arange(camera_ns[0], camera_ns[-1], 1e9 / self.steering_hz)
            jitter = rng.uniform(-self.jitter_ms, self.jitter_ms, len(regular)) * 1e6
            stamps.append(np.round(regular + jitter + 1e9 / self.steering_hz / 3).astype(np.int64))
        stamps = np.unique(np.concatenate(stamps))
        if self.drop_steering_s is not None:
            start, end = (camera_ns[0] + np.asarray(self.drop_steering_s) * 1e9).astype(np.int64)
            stamps = stamps[(stamps < start) | (stamps > end)]
        return stamps, np.interp(stamps, camera_ns, angles)


def typestore(ros1: bool = False):
    from rosbags.typesys import Stores, get_typestore

    from ltfed.data.readers.rosbag import typestore as ltfed_typestore

    return get_typestore(Stores.ROS1_NOETIC) if ros1 else ltfed_typestore()


def _stamp(store, ns: int):
    time = store.types["builtin_interfaces/msg/Time"]
    return time(sec=int(ns // 10**9), nanosec=int(ns % 10**9))


def _header(store, ns: int, ros1: bool):
    header = store.types["std_msgs/msg/Header"]
    return header(seq=0, stamp=_stamp(store, ns), frame_id="cam") if ros1 else header(stamp=_stamp(store, ns),
                                                                                      frame_id="cam")


def image_message(store, frame: np.ndarray, ns: int, *, encoding: str = "rgb8", compressed: str = "",
                  ros1: bool = False):
    """A sensor_msgs Image (rgb8 or bgr8) or, with `compressed` ("png", "jpeg"), a CompressedImage of `frame`."""
    header = _header(store, ns, ros1)
    if compressed:
        buffer = io.BytesIO()
        Image.fromarray(frame).save(buffer, format=compressed.upper())
        kind = store.types["sensor_msgs/msg/CompressedImage"]
        return kind(header=header, format=compressed, data=np.frombuffer(buffer.getvalue(), dtype=np.uint8))
    pixels = frame[..., ::-1] if encoding == "bgr8" else frame
    kind = store.types["sensor_msgs/msg/Image"]
    height, width = frame.shape[:2]
    return kind(header=header, height=height, width=width, encoding=encoding, is_bigendian=0, step=3 * width,
                data=np.ascontiguousarray(pixels).reshape(-1))


def drive_message(store, angle: float, ns: int, *, kind: str = "ackermann", speed: float = 5.0):
    """An AckermannDriveStamped, a Twist (angular.z = the value, linear.x = speed) or a std_msgs Float64."""
    if kind == "ackermann":
        drive = store.types["ackermann_msgs/msg/AckermannDrive"](steering_angle=angle, steering_angle_velocity=0.0,
                                                               speed=speed, acceleration=0.0, jerk=0.0)
        return store.types["ackermann_msgs/msg/AckermannDriveStamped"](header=_header(store, ns, False), drive=drive)
    if kind == "twist":
        vector = store.types["geometry_msgs/msg/Vector3"]
        return store.types["geometry_msgs/msg/Twist"](linear=vector(x=speed, y=0.0, z=0.0),
                                                      angular=vector(x=0.0, y=0.0, z=angle))
    return store.types["std_msgs/msg/Float64"](data=angle)


def write_bag(path: Path, frames: np.ndarray, angles: np.ndarray, *, storage: str = "sqlite3",
              schedule: Schedule | None = None, camera_topic: str = "/camera/image", steering_topic: str = "/drive",
              drive: str = "ackermann", encoding: str = "rgb8", compressed: str = "",
              camera_ns: np.ndarray | None = None, speed: float = 5.0, custom_data: dict | None = None) -> Path:
    """A recording of `frames` and `angles` (one per frame): storage "sqlite3" or "mcap" (a ROS 2 bag folder at
    `path`), or "ros1" (a .bag file at `path`). Returns the path to read."""
    schedule = schedule or Schedule()
    ros1 = storage == "ros1"
    store = typestore(ros1)
    camera_ns = schedule.camera_ns(len(frames)) if camera_ns is None else camera_ns
    steer_ns, steer_values = schedule.steering(np.sort(camera_ns), angles[np.argsort(camera_ns)])
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    drive_type = {"ackermann": "ackermann_msgs/msg/AckermannDriveStamped", "twist": "geometry_msgs/msg/Twist",
                  "float": "std_msgs/msg/Float64"}[drive]
    messages = [(int(ns), 0, i) for i, ns in enumerate(camera_ns)] + [(int(ns), 1, i) for i, ns in enumerate(steer_ns)]
    messages.sort(key=lambda m: m[0])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        serialise = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=8, storage_plugin=plugin)
        serialise = store.serialize_cdr
    with writer:
        for key, value in (custom_data or {}).items():
            writer.set_custom_data(key, value)
        camera = writer.add_connection(camera_topic, image_type, typestore=store)
        steering = writer.add_connection(steering_topic, drive_type, typestore=store)
        for ns, topic, i in messages:
            if topic == 0:
                message = image_message(store, frames[i], ns, encoding=encoding, compressed=compressed, ros1=ros1)
                writer.write(camera, ns + schedule.log_delay_ns, serialise(message, image_type))
            else:
                message = drive_message(store, float(steer_values[i]), ns, kind=drive, speed=speed)
                writer.write(steering, ns + schedule.log_delay_ns, serialise(message, drive_type))
    return path


def write_folder(frames: np.ndarray, angles: np.ndarray, folder: Path) -> None:
    """One episode in the `folder:` format: PNG frames (lossless) and steering.csv."""
    folder.mkdir(parents=True)
    rows = ["frame,steering"]
    for j, frame in enumerate(frames):
        Image.fromarray(frame).save(folder / f"f_{j:04d}.png")
        rows.append(f"f_{j:04d}.png,{float(angles[j])!r}")
    (folder / "steering.csv").write_text("\n".join(rows) + "\n")


# the message definitions an MCAP writer registers (ROS 2 .msg text, dependencies after `MSG:` separators)
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_SEPARATOR = "=" * 80 + "\n"
IMAGE_MSGDEF = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
                "uint32 step\nuint8[] data\n" + _SEPARATOR + "MSG: std_msgs/Header\n" + _HEADER + _SEPARATOR
                + "MSG: builtin_interfaces/Time\n" + _TIME)
DRIVE_MSGDEF = ("std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n" + _SEPARATOR
                + "MSG: ackermann_msgs/AckermannDrive\nfloat32 steering_angle\nfloat32 steering_angle_velocity\n"
                "float32 speed\nfloat32 acceleration\nfloat32 jerk\n" + _SEPARATOR + "MSG: std_msgs/Header\n"
                + _HEADER + _SEPARATOR + "MSG: builtin_interfaces/Time\n" + _TIME)


def write_mcap(path: Path, frames: np.ndarray, angles: np.ndarray, schedule: Schedule | None = None) -> Path:
    """A bare MCAP file as Foxglove's tools write it (`mcap_ros2.writer`, no rosbag2 metadata): an Image topic
    and an AckermannDriveStamped topic, stamped as `write_bag` stamps them."""
    from mcap_ros2.writer import Writer

    schedule = schedule or Schedule()
    camera_ns = schedule.camera_ns(len(frames))
    steer_ns, steer_values = schedule.steering(camera_ns, angles)

    def stamp(ns: int) -> dict:
        return {"stamp": {"sec": int(ns // 10**9), "nanosec": int(ns % 10**9)}, "frame_id": "cam"}

    messages = [(int(ns), 0, i) for i, ns in enumerate(camera_ns)] + [(int(ns), 1, i) for i, ns in enumerate(steer_ns)]
    with open(path, "wb") as handle:
        writer = Writer(handle)
        image = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        drive = writer.register_msgdef("ackermann_msgs/msg/AckermannDriveStamped", DRIVE_MSGDEF)
        for ns, topic, i in sorted(messages):
            logged = ns + schedule.log_delay_ns
            if topic == 0:
                height, width = frames.shape[1:3]
                writer.write_message(topic="/camera/image", schema=image, log_time=logged, publish_time=logged,
                                     message={"header": stamp(ns), "height": height, "width": width,
                                              "encoding": "rgb8", "is_bigendian": 0, "step": 3 * width,
                                              "data": frames[i].tobytes()})
            else:
                writer.write_message(topic="/drive", schema=drive, log_time=logged, publish_time=logged,
                                     message={"header": stamp(ns), "drive": {
                                         "steering_angle": float(steer_values[i]), "steering_angle_velocity": 0.0,
                                         "speed": 5.0, "acceleration": 0.0, "jerk": 0.0}})
        writer.finish()
    return path
