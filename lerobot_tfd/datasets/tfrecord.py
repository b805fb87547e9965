"""TFRecord files and `tf.train.Example` messages without TensorFlow.

TFRecord framing (TensorFlow's `tensorflow/core/lib/io/record_writer.cc`), per record:

    uint64 length (little endian) | uint32 masked_crc32c(length bytes) | data[length]
    | uint32 masked_crc32c(data)

with `masked(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8 (mod 2^32)` over CRC-32C (Castagnoli, computed by
`google-crc32c`). `tf.train.Example` (`tensorflow/core/example/{example,feature}.proto`) is rebuilt here as a
protobuf message type from its descriptor, so the messages parse with the installed `protobuf` alone:

    Example { Features features = 1; }            Features { map<string, Feature> feature = 1; }
    Feature { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any, BinaryIO

import google_crc32c
import numpy as np

from lerobot_tfd.errors import UserInputError

_MASK_DELTA = 0xA282EAD8


class TFRecordError(UserInputError):
    """A TFRecord file that is truncated or fails its checksums; the message names the file and the record."""


def masked_crc(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def read_records(path: str | Path, verify: bool = True) -> Iterator[bytes]:
    """The records of a TFRecord file, in order; a `TFRecordError` naming the file and record on damage."""
    path = Path(path)
    with path.open("rb") as f:
        index = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                raise TFRecordError(
                    f"{path}: record {index} is truncated (header of {len(header)} of 12 bytes)"
                )
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if verify and masked_crc(header[:8]) != length_crc:
                raise TFRecordError(f"{path}: record {index} fails its length checksum (corrupt file)")
            data = f.read(length)
            footer = f.read(4)
            if len(data) < length or len(footer) < 4:
                raise TFRecordError(f"{path}: record {index} is truncated ({len(data)} of {length} bytes)")
            if verify and masked_crc(data) != struct.unpack("<I", footer)[0]:
                raise TFRecordError(f"{path}: record {index} fails its data checksum (CRC32C mismatch)")
            yield data
            index += 1


def write_record(f: BinaryIO, data: bytes) -> None:
    length = struct.pack("<Q", len(data))
    f.write(length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data)))


@cache
def example_class() -> Any:
    """The `tf.train.Example` message class, built from its descriptor."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    f = descriptor_pb2.FileDescriptorProto(
        name="lerobot_tfd_tf_example.proto", package="tensorflow", syntax="proto3"
    )
    label_rep = descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED
    label_opt = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
    types = descriptor_pb2.FieldDescriptorProto
    for name, kind, packed in (
        ("BytesList", types.TYPE_BYTES, False),
        ("FloatList", types.TYPE_FLOAT, True),
        ("Int64List", types.TYPE_INT64, True),
    ):
        msg = f.message_type.add(name=name)
        field = msg.field.add(name="value", number=1, label=label_rep, type=kind)
        if packed:
            field.options.packed = True
    feature = f.message_type.add(name="Feature")
    feature.oneof_decl.add(name="kind")
    for number, (name, type_name) in enumerate(
        (("bytes_list", "BytesList"), ("float_list", "FloatList"), ("int64_list", "Int64List")), start=1
    ):
        feature.field.add(
            name=name,
            number=number,
            label=label_opt,
            type=types.TYPE_MESSAGE,
            type_name=f".tensorflow.{type_name}",
            oneof_index=0,
        )
    features = f.message_type.add(name="Features")
    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, label=label_opt, type=types.TYPE_STRING)
    entry.field.add(
        name="value", number=2, label=label_opt, type=types.TYPE_MESSAGE, type_name=".tensorflow.Feature"
    )
    features.field.add(
        name="feature",
        number=1,
        label=label_rep,
        type=types.TYPE_MESSAGE,
        type_name=".tensorflow.Features.FeatureEntry",
    )
    example = f.message_type.add(name="Example")
    example.field.add(
        name="features", number=1, label=label_opt, type=types.TYPE_MESSAGE, type_name=".tensorflow.Features"
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tensorflow.Example"))


def parse_example(data: bytes) -> dict[str, np.ndarray | list[bytes]]:
    """Serialized Example -> {key: float32 / int64 array, or a list of bytes}."""
    msg = example_class()()
    msg.ParseFromString(data)
    out: dict[str, np.ndarray | list[bytes]] = {}
    for key, feature in msg.features.feature.items():
        kind = feature.WhichOneof("kind")
        if kind == "bytes_list":
            out[key] = list(feature.bytes_list.value)
        elif kind == "float_list":
            out[key] = np.asarray(feature.float_list.value, dtype=np.float32)
        elif kind == "int64_list":
            out[key] = np.asarray(feature.int64_list.value, dtype=np.int64)
        else:
            out[key] = np.zeros(0, dtype=np.float32)  # an empty feature
    return out


def build_example(values: dict[str, Any]) -> bytes:
    """{key: floats | ints | list of bytes} -> serialized Example (for tests and generated inputs)."""
    msg = example_class()()
    for key, value in values.items():
        feature = msg.features.feature[key]
        if isinstance(value, list | tuple) and value and isinstance(value[0], bytes):
            feature.bytes_list.value.extend(value)
        else:
            arr = np.asarray(value)
            if arr.dtype.kind in "biu":
                feature.int64_list.value.extend(arr.reshape(-1).astype(np.int64).tolist())
            else:
                feature.float_list.value.extend(arr.reshape(-1).astype(np.float32).tolist())
    return msg.SerializeToString()
