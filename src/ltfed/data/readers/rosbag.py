"""`rosbag:PATH?camera=TOPIC&steering=TOPIC.FIELD` (and `mcap:PATH?...`): ROS 1 bags, ROS 2 bags (sqlite3 or MCAP
storage) and MCAP files of ROS 2 messages, read with `rosbags` (pure Python, no ROS install:
`pip install 'ltfed[ros]'`).

PATH is one recording (a ROS 2 bag folder with its metadata.yaml, a `.bag` or a `.mcap` file) or a folder
holding several, found recursively; each is a container whose frames are split into episodes at camera
pauses longer than `data.reader.episode_gap_s`, with the container's path under PATH as their condition.

Query keys:
  camera    the image topic: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16) or CompressedImage
            (JPEG, PNG). Optional where the recording has one image topic.
  steering  TOPIC.FIELD, the field path inside the message (`/drive.drive.steering_angle`). Optional where the
            recording has one ackermann_msgs AckermannDriveStamped (drive.steering_angle) or AckermannDrive
            (steering_angle) topic. Its unit is `data.reader.steering_unit` (a geometry_msgs Twist's angular.z
            is a yaw rate: set steering_unit = yaw_rate).
  speed     FIELD of the steering message that holds the speed (m/s), for steering_unit = yaw_rate (default:
            linear.x of a Twist or TwistStamped, drive.speed / speed of an Ackermann message).
  silos     the federation's silos: folder, a mapping file, or a `custom_data` key of the bags' metadata
            (`streams.assign_silos`).

Clock: the messages' header stamps where both topics' messages have a header, else the times the recorder
logged for both. Every frame gets the steering at its time (`timesync.synchronise`: nearest or linear,
within `data.reader.sync_tolerance_ms`); a frame without one is dropped and counted, and cuts its episode.

Bad input, each one line naming the file (and the time from its first frame, where a frame is at fault): a
topic the recording lacks (the line lists the topics it has), a message type that is not an image, a field
the steering message lacks (the line lists its fields), steering timestamps that go back, a recording that
cannot be read (a corrupt chunk). Per frame, under `data.reader.on_bad_frame`: a camera timestamp that does
not increase, a steering angle beyond `data.reader.max_steering_rad`, an image that cannot be decoded.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from PIL import Image

from ltfed.data.readers.base import ReaderConfig
from ltfed.data.readers.streams import BadFrame, Container, StreamListing, add_synchronised, listing_settings
from ltfed.data.readers.timesync import steering_angle_rad
from ltfed.errors import ConfigError, DataError

QUERY_KEYS = ("camera", "steering", "speed", "silos")  # silos: every stream kind's (`streams.assign_silos`)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
# (message type, steering field, speed field) found without a `steering=` key
DRIVE_TYPES = (("ackermann_msgs/msg/AckermannDriveStamped", "drive.steering_angle", "drive.speed"),
               ("ackermann_msgs/msg/AckermannDrive", "steering_angle", "speed"))
SPEED_FIELDS = {"geometry_msgs/msg/Twist": "linear.x", "geometry_msgs/msg/TwistStamped": "twist.linear.x",
                **{t: speed for t, _, speed in DRIVE_TYPES}}
# ackermann_msgs is not in the standard type stores: its definitions, for recordings that do not carry them
ACKERMANN_MSGS = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
                                         "float32 acceleration\nfloat32 jerk\n",
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n",
}
# bytes per pixel and channel order of raw sensor_msgs/Image encodings
ENCODINGS = {"rgb8": (3, "RGB"), "bgr8": (3, "BGR"), "rgba8": (4, "RGBA"), "bgra8": (4, "BGRA"), "mono8": (1, "L"),
             "8uc1": (1, "L"), "8uc3": (3, "BGR"), "mono16": (2, "I;16"), "16uc1": (2, "I;16")}


def require_rosbags() -> Any:
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError:
        raise ConfigError("rosbag/mcap sources need rosbags: pip install 'ltfed[ros]'") from None
    import rosbags

    return rosbags


def containers_under(path: Path, kind: str) -> list[Path]:
    """The recordings at `path`: itself, or every one found under a folder, in name order."""
    if not path.exists():
        raise DataError(f"{path}: not found")
    if path.is_file() or (path / "metadata.yaml").is_file():
        return [path]
    found = sorted(p for p in path.rglob("*") if (p.is_dir() and (p / "metadata.yaml").is_file())
                   or (p.is_file() and p.suffix in (".bag", ".mcap") and not (p.parent / "metadata.yaml").is_file()))
    if not found:
        raise DataError(f"{path}: no recording found ({kind}: a ROS 2 bag folder with metadata.yaml, a .bag or .mcap "
                        f"file, or a folder holding them)")
    return found


def typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in ACKERMANN_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _open(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as error:  # noqa: BLE001 - any reader failure is this file's, in one line
        raise DataError(f"{path}: cannot read this recording ({type(error).__name__}: {error})") from None
    return reader


def _topics(reader: Any) -> str:
    return ", ".join(f"{c.topic} ({c.msgtype}, {c.msgcount} messages)" for c in reader.connections)


def _connection(reader: Any, path: Path, topic: str | None, what: str, types: tuple[str, ...]) -> Any:
    """The connection of `topic`, or the only one of `types` where topic is None; DataError listing the topics."""
    if topic is None:
        matching = [c for c in reader.connections if c.msgtype in types]
        if len(matching) != 1:
            found = "none" if not matching else f"{len(matching)}: " + ", ".join(c.topic for c in matching)
            raise DataError(f"{path}: name the {what} topic ({what}=TOPIC): topics of {list(types)} found: {found}; "
                            f"the recording has {_topics(reader)}")
        return matching[0]
    named = [c for c in reader.connections if c.topic == topic]
    if not named:
        raise DataError(f"{path}: no topic {topic}; the recording has {_topics(reader)}")
    return named[0]


def field_of(message: Any, path: str, where: str) -> float:
    """The number at dotted `path` inside `message`; DataError listing the fields where one is missing."""
    node = message
    for part in path.split("."):
        if not hasattr(node, part):
            fields = [f for f in getattr(type(node), "__dataclass_fields__", {}) if not f.startswith("_")]
            raise DataError(f"{where}: the message has no field {part!r} (of {path!r}); its fields: {fields}")
        node = getattr(node, part)
    try:
        return float(node)
    except (TypeError, ValueError):
        raise DataError(f"{where}: field {path!r} is not a number ({type(node).__name__})") from None


def _stamp_ns(message: Any) -> int | None:
    header = getattr(message, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    return int(stamp.sec) * 1_000_000_000 + int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))


def _raw_header_stamp_ns(raw: bytes, ros2: bool) -> int | None:
    """The header stamp at the start of a serialised message (ROS 2 CDR: after the 4-byte encapsulation, sec
    int32 and nanosec uint32; ROS 1: after the uint32 seq, sec and nsec uint32), without deserialising it."""
    if ros2:
        if len(raw) < 12:
            return None
        little = raw[1] == 1  # encapsulation kind: CDR_LE = 0x0001, CDR_BE = 0x0000
        sec, nanosec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    else:
        if len(raw) < 12:
            return None
        sec, nanosec = struct.unpack_from("<II", raw, 4)
    return sec * 1_000_000_000 + nanosec


def has_header(reader: Any, connection: Any) -> bool:
    fields = reader.typestore.fielddefs.get(connection.msgtype)
    return bool(fields) and fields[1] and fields[1][0][0] == "header"


def image_of(message: Any, msgtype: str) -> Image.Image:
    """A sensor_msgs Image or CompressedImage as a PIL image (ValueError for an encoding it cannot show)."""
    if msgtype.endswith("CompressedImage"):
        image = Image.open(io.BytesIO(bytes(message.data)))
        image.load()
        return image
    encoding = str(message.encoding).lower()
    if encoding not in ENCODINGS:
        raise ValueError(f"image encoding {message.encoding!r} is not supported (use one of {sorted(ENCODINGS)})")
    depth, order = ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.frombuffer(bytes(message.data), dtype=np.uint8)
    if height * width == 0 or step < width * depth or len(data) < height * step:
        raise ValueError(f"image of {width}x{height} ({encoding}, step {step}) holds {len(data)} bytes")
    rows = data[:height * step].reshape(height, step)[:, :width * depth]
    if depth == 2:  # 16-bit grey: its top byte
        pixels = rows.reshape(height, width, 2)
        return Image.fromarray(np.ascontiguousarray(pixels[..., 0 if message.is_bigendian else 1]), "L")
    pixels = rows.reshape(height, width, depth) if depth > 1 else rows
    if order in ("BGR", "BGRA"):
        pixels = pixels[..., [2, 1, 0, *([3] if depth == 4 else [])]]
    return Image.fromarray(np.ascontiguousarray(pixels), {"BGR": "RGB", "BGRA": "RGBA"}.get(order, order))


def read(path: Path, config: ReaderConfig, query: dict[str, str], *, kind: str = "rosbag",
         bad: BadFrame) -> StreamListing:
    """The `StreamListing` of every recording at `path` (module docstring)."""
    require_rosbags()
    if kind == "mcap" and path.is_file() and path.suffix != ".mcap":
        raise DataError(f"{path}: an mcap: source is a .mcap file (or a folder of them); use rosbag: for a .bag")
    root = path if path.is_dir() else path.parent
    listing = StreamListing(root=root, containers=[], episodes=[], settings=listing_settings(config, query))
    for file in containers_under(path, kind):
        _read_container(file, root, config, query, listing, bad)
    return listing


def _read_container(file: Path, root: Path, config: ReaderConfig, query: dict[str, str], listing: StreamListing,
                    bad: BadFrame) -> None:
    reader = _open(file)
    try:
        camera = _connection(reader, file, query.get("camera"), "camera", IMAGE_TYPES)
        if camera.msgtype not in IMAGE_TYPES:
            raise DataError(f"{file}: topic {camera.topic} is {camera.msgtype}, not an image ({list(IMAGE_TYPES)})")
        steer_topic, _, steer_field = query["steering"].partition(".") if "steering" in query else (None, "", "")
        steering = _connection(reader, file, steer_topic, "steering", tuple(t for t, _, _ in DRIVE_TYPES))
        if not steer_field:
            known = {t: f for t, f, _ in DRIVE_TYPES}
            if steering.msgtype not in known:
                raise DataError(f"{file}: name the steering field (steering={steering.topic}.FIELD): "
                                f"{steering.msgtype} is not an Ackermann message")
            steer_field = known[steering.msgtype]
        speed_field = query.get("speed") or SPEED_FIELDS.get(steering.msgtype)
        if config.steering_unit == "yaw_rate" and not speed_field:
            raise DataError(f"{file}: steering_unit = yaw_rate needs the speed: speed=FIELD of {steering.msgtype}")
        by_header = has_header(reader, camera) and has_header(reader, steering)
        camera_ns, steer_ns, values, speeds = _read_times(reader, file, camera, steering, steer_field,
                                                          speed_field if config.steering_unit == "yaw_rate" else None,
                                                          by_header)
    finally:
        reader.close()
    if len(steer_ns) > 1 and np.any(np.diff(steer_ns) < 0):
        first = int(np.argmax(np.diff(steer_ns) < 0)) + 1
        raise DataError(f"{file}: the steering timestamps of {steering.topic} go back at message {first} "
                        f"(t = {(steer_ns[first] - steer_ns[0]) / 1e9:.3f} s)")
    angles = steering_angle_rad(values, config.steering_unit, steering_ratio=config.steering_ratio,
                                wheelbase_m=config.wheelbase_m, speed_mps=speeds, min_speed_mps=config.min_speed_mps)
    name = str(file.relative_to(root)) if file != root else file.name
    container = Container(path=file, identity=f"{camera.topic}|{steering.topic}.{steer_field}|{by_header}",
                          times_ns=camera_ns, payloads=_payloads(file, camera.topic),
                          decode_payload=lambda message, msgtype=camera.msgtype: image_of(message, msgtype))
    add_synchronised(listing, container, name, steering.topic, steer_ns, angles, config, bad,
                     info=custom_data(file))


def custom_data(file: Path) -> dict[str, str]:
    """A ROS 2 bag's `custom_data` (its metadata.yaml: the vehicle, the weather, ... where the recorder set them),
    which `silos=KEY` can name; {} for other recordings."""
    metadata = file / "metadata.yaml" if file.is_dir() else None
    if metadata is None or not metadata.is_file():
        return {}
    from ruamel.yaml import YAML

    try:
        values = YAML(typ="safe").load(metadata.read_text(encoding="utf-8"))
    except Exception as error:  # noqa: BLE001 - the YAML parser's failure is this file's, in one line
        raise DataError(f"{metadata}: not valid YAML ({type(error).__name__}: {error})") from None
    data = (values or {}).get("rosbag2_bagfile_information", {}).get("custom_data") or {}
    reserved = {"condition", "source", "group", "frames", "silo"}
    return {str(k): str(v) for k, v in data.items() if str(k) not in reserved} if isinstance(data, dict) else {}


def _read_times(reader: Any, file: Path, camera: Any, steering: Any, steer_field: str, speed_field: str | None,
                by_header: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(camera ns, steering ns, steering values, speeds or None) of one recording, in recording order."""
    camera_ns, steer_ns, values, speeds = [], [], [], []
    ros2 = bool(getattr(reader, "is2", True))
    last = 0
    try:
        # every connection of the two topics (a ROS 1 topic with several publishers has one each), as `_payloads`
        wanted = [c for c in reader.connections if c.topic in (camera.topic, steering.topic)]
        for connection, logged, raw in reader.messages(connections=wanted):
            last = logged
            if connection.topic == camera.topic:
                stamp = _raw_header_stamp_ns(raw, ros2) if by_header else None
                camera_ns.append(stamp if stamp is not None else logged)
            else:
                message = reader.deserialize(raw, connection.msgtype)
                stamp = _stamp_ns(message) if by_header else None
                steer_ns.append(stamp if stamp is not None else logged)
                where = f"{file}: {steering.topic}"
                values.append(field_of(message, steer_field, where))
                if speed_field:
                    speeds.append(field_of(message, speed_field, where))
    except DataError:
        raise
    except Exception as error:  # noqa: BLE001 - a corrupt chunk or message: this file's, with the time reached
        raise DataError(f"{file}: cannot read the recording after log time {last / 1e9:.3f} s "
                        f"({type(error).__name__}: {error})") from None
    if not camera_ns:
        raise DataError(f"{file}: topic {camera.topic} holds no messages")
    if not steer_ns:
        raise DataError(f"{file}: topic {steering.topic} holds no messages")
    return (np.asarray(camera_ns, np.int64), np.asarray(steer_ns, np.int64), np.asarray(values, np.float64),
            np.asarray(speeds, np.float64) if speed_field else None)


def _payloads(file: Path, topic: str) -> Callable[[np.ndarray], Iterator[Any]]:
    """The camera messages of `topic` at the given indices (ascending), deserialised, streamed from `file`."""

    def payloads(indices: np.ndarray) -> Iterator[Any]:
        wanted = iter(np.asarray(indices, dtype=np.int64).tolist())
        target = next(wanted, None)
        reader, i, logged = _open(file), 0, 0
        try:
            connections = [c for c in reader.connections if c.topic == topic]
            messages = reader.messages(connections=connections)
            while target is not None:
                try:
                    connection, logged, raw = next(messages)
                    message = reader.deserialize(raw, connection.msgtype) if i == target else None
                except StopIteration:
                    raise DataError(f"{file}: {topic} ended at message {i}, before the frames it listed") from None
                except Exception as error:  # noqa: BLE001 - a corrupt chunk or message: this file's, with its time
                    raise DataError(f"{file}: cannot read {topic} message {i} at log time {logged / 1e9:.3f} s "
                                    f"({type(error).__name__}: {error})") from None
                if message is not None:
                    yield message
                    target = next(wanted, None)
                i += 1
        finally:
            reader.close()

    return payloads
