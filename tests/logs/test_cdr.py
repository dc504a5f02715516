"""The hand-packed CDR is mcap_ros2's wire format: its decoder reads our bytes, its encoder writes them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from shield_data.logs import EpisodeWriter, messages, read_episode
from shield_data.logs.cdr import CDR_LE, cdr_struct, encode_string, stamped_struct
from shield_data.schema import ActionSource

ENCODERS = {name: serialize_dynamic(name, text)[name] for name, text in messages.MSGDEFS.items()}


@pytest.mark.parametrize("names", [["a"], ["ab", "c"], ["vx", "vy", "vz"], ["x", "yy", "zzz", "w", "q"]])
def test_every_message_re_encodes_to_our_bytes(tmp_path: Path, names: list[str]) -> None:
    """Labels of every length mod 4 and every action width exercise the CDR alignment padding."""
    rng = np.random.default_rng(len(names))
    path = tmp_path / "e.mcap"
    with EpisodeWriter(path, meta_start={"note": "é ü"}) as log:
        t0 = 1_999_999_999_000_000_000  # seconds close to the int32 limit of builtin_interfaces/Time
        for k in range(3):
            t = t0 + k * 50_000_000
            log.write_state(t, rng.normal(size=6), rng.normal(size=7), rng.normal(size=6), rng.normal(size=6))
            log.write_image(t, rng.integers(0, 256, (3, 5, 3), dtype=np.uint8))
            if k < 2:
                log.write_step(t, rng.uniform(-1, 1, len(names)), names, rng.normal(size=6), ActionSource(k))
                log.write_label(t + 50_000_000, float(k), bool(k), False)
    seen = set()
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert ENCODERS[schema.name](decoded) == message.data, channel.topic
            seen.add(schema.name)
    assert seen == set(messages.MSGDEFS)
    assert read_episode(path).action.shape == (2, len(names))


def test_the_packers_equal_the_encoder_on_given_messages() -> None:
    st, frame = stamped_struct("reset", 6)
    ours = CDR_LE + st.pack(7, 123, len(frame) + 1, frame, 1.0, -2.0, 3.5, 0.0, 1e-9, -1e9)
    msg = {"header": {"stamp": {"sec": 7, "nanosec": 123}, "frame_id": "reset"},
           "twist": {"linear": {"x": 1.0, "y": -2.0, "z": 3.5}, "angular": {"x": 0.0, "y": 1e-9, "z": -1e9}}}
    assert ours == ENCODERS[messages.TWIST_STAMPED](msg)
    for text in ("", "a", "agent", "correction", "ü"):
        assert encode_string(text) == ENCODERS[messages.STRING]({"data": text})
    # a string, then a float64: padded to 8 bytes counted from after the encapsulation header
    assert cdr_struct(1, "d").size == 4 + 2 + 2 + 8
