"""Scalar logs TensorBoard reads, written without TensorBoard (or protobuf) installed.

An event file is a TFRecord stream: each record is `length (uint64 LE)`, `masked crc32c of
the length (uint32 LE)`, `data`, `masked crc32c of data`; each data is an `Event` protobuf
(wall_time = 1: double, step = 2: int64, file_version = 3: string, summary = 5: Summary),
a `Summary` holds repeated `Value`s (tag = 1: string, simple_value = 2: float). Those few
fields are encoded by hand below.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from pathlib import Path


def _crc32c_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), the checksum TFRecord uses."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(value: int) -> bytes:
    out = bytearray()
    value &= (1 << 64) - 1
    while True:
        bits = value & 0x7F
        value >>= 7
        if value:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def _length_delimited(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def _float32(value: float) -> bytes:
    """`value` as a little-endian float32; beyond float32's range it is ±inf (as a float32 cast gives)."""
    try:
        return struct.pack("<f", value)
    except OverflowError:
        return struct.pack("<f", math.copysign(math.inf, value))


def encode_event(*, wall_time: float, step: int = 0, file_version: str | None = None,
                 scalars: dict[str, float] | None = None) -> bytes:
    """An `Event` protobuf with the given fields."""
    out = bytearray(_varint(1 << 3 | 1) + struct.pack("<d", wall_time))
    if step:
        out += _varint(2 << 3 | 0) + _varint(step)
    if file_version is not None:
        out += _length_delimited(3, file_version.encode())
    if scalars:
        values = b"".join(
            _length_delimited(1, _length_delimited(1, tag.encode()) + _varint(2 << 3 | 5) + _float32(value))
            for tag, value in scalars.items()
        )
        out += _length_delimited(5, values)
    return bytes(out)


def encode_record(data: bytes) -> bytes:
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length)) + data + struct.pack("<I", masked_crc32c(data))


class ScalarWriter:
    """Appends scalars to `<folder>/events.out.tfevents.<time>.<host>` (one file per writer)."""

    def __init__(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self.path = folder / f"events.out.tfevents.{int(now)}.{socket.gethostname()}"
        with open(self.path, "ab") as handle:
            handle.write(encode_record(encode_event(wall_time=now, file_version="brain.Event:2")))

    def add_scalars(self, step: int, scalars: dict[str, float]) -> None:
        with open(self.path, "ab") as handle:
            handle.write(encode_record(encode_event(wall_time=time.time(), step=step, scalars=scalars)))


def read_records(path: str | Path) -> list[bytes]:
    """The data of every record of a TFRecord file, checking both checksums (for tests and tools)."""
    raw = Path(path).read_bytes()
    out, offset = [], 0
    while offset < len(raw):
        header = raw[offset:offset + 8]
        (length,) = struct.unpack("<Q", header)
        (length_crc,) = struct.unpack("<I", raw[offset + 8:offset + 12])
        data = raw[offset + 12:offset + 12 + length]
        (data_crc,) = struct.unpack("<I", raw[offset + 12 + length:offset + 16 + length])
        if length_crc != masked_crc32c(header) or data_crc != masked_crc32c(data):
            raise ValueError(f"{path}: corrupt record at byte {offset}")
        out.append(data)
        offset += 16 + length
    return out
