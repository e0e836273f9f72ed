"""Hand-written TensorBoard event files: checksums and protobuf fields as TensorBoard reads them."""

import struct

from ltfed.tensorboard import ScalarWriter, crc32c, encode_event, read_records


def test_crc32c_matches_the_standard_check_value():
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C catalogue's check value
    assert crc32c(b"") == 0


def test_an_event_encodes_wall_time_step_and_scalars_as_protobuf():
    data = encode_event(wall_time=1.5, step=300, scalars={"loss": 0.25})
    assert data[:9] == b"\x09" + struct.pack("<d", 1.5)  # field 1, fixed64
    assert data[9:12] == b"\x10\xac\x02"  # field 2, varint 300
    assert data[12] == 0x2A  # field 5: the Summary, length-delimited
    assert b"\x0a\x04loss" in data and b"\x15" + struct.pack("<f", 0.25) in data


def test_the_writer_appends_valid_records(tmp_path):
    writer = ScalarWriter(tmp_path / "tb")
    writer.add_scalars(1, {"test_rmse": 0.1})
    writer.add_scalars(2, {"test_rmse": 0.05, "train_loss": 0.3})
    records = read_records(writer.path)  # raises on a bad checksum
    assert len(records) == 3 and b"brain.Event:2" in records[0]
    assert b"train_loss" in records[2]
    assert writer.path.name.startswith("events.out.tfevents.")


def test_a_value_beyond_float32_is_written_as_infinity_not_an_error():
    data = encode_event(wall_time=0.0, scalars={"loss": 1e60, "neg": -1e300})
    assert struct.pack("<f", float("inf")) in data and struct.pack("<f", float("-inf")) in data
