"""Little-endian CDR (XCDR1) packing of the log's ROS 2 messages with precompiled structs."""

from __future__ import annotations

import struct

# This is the wire format mcap_ros2 writes and reads (``mcap_ros2._dynamic.serialize_dynamic`` with the
# definitions in logs/messages.py); tests/logs check our bytes equal its encoder's output and decode with its
# decoder. The packer exists for speed only: the generic encoder costs about 9 us per message against
# 0.3 us here, which benchmarks/data_path.py shows as write throughput (``mcap_write_msgs_per_s`` against
# ``mcap_write_mcap_ros2_encoder_msgs_per_s``).
__all__ = ["BOOL", "CDR_LE", "FLOAT32", "cdr_struct", "encode_string", "stamped_struct"]

CDR_LE = b"\x00\x01\x00\x00"
"""Encapsulation header: CDR little-endian, no options. Field offsets align after it."""


def cdr_struct(*parts: str | int) -> struct.Struct:
    """A struct for one CDR layout (without the 4-byte encapsulation header).

    Parts: ``"<n><code>"`` for n primitives of a :mod:`struct` code, or an int for a string of that many
    UTF-8 bytes (uint32 length including the NUL, the bytes, the NUL). Each primitive is aligned to its
    size, counted from the end of the encapsulation header, as CDR requires.
    """
    fmt, off = "<", 0
    for part in parts:
        if isinstance(part, int):
            count, code, tail = 1, "I", part + 1
        else:
            count, code, tail = int(part[:-1] or 1), part[-1], 0
        size = struct.calcsize(code)
        pad = -off % size
        fmt += (f"{pad}x" if pad else "") + f"{count}{code}"
        off += pad + size * count
        if tail:
            fmt += f"{tail}s"
            off += tail
    return struct.Struct(fmt)


def stamped_struct(frame_id: str, n_float64: int) -> tuple[struct.Struct, bytes]:
    """Struct and encoded frame id of a ``std_msgs/Header`` followed by ``n_float64`` float64 fields
    (``PoseStamped``: 7, ``TwistStamped`` / ``WrenchStamped``: 6). Pack with ``sec, nanosec,
    len(frame) + 1, frame, *values``."""
    frame = frame_id.encode()
    return cdr_struct("i", "I", len(frame), f"{n_float64}d"), frame


def encode_string(text: str) -> bytes:
    """A whole ``std_msgs/msg/String`` message."""
    data = text.encode()
    return CDR_LE + struct.pack("<I", len(data) + 1) + data + b"\0"


FLOAT32 = struct.Struct("<f")
"""The body of a ``std_msgs/msg/Float32``."""
BOOL = struct.Struct("<B")
"""The body of a ``std_msgs/msg/Bool``."""
