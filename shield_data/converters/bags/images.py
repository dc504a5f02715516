"""Camera frames of a bag: raw ``sensor_msgs/Image`` rows and JPEG/PNG ``CompressedImage`` -> RGB arrays."""

from __future__ import annotations

import io
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from shield_data.converters.bags.errors import ImageDecodeError

__all__ = ["COMPRESSED_IMAGE", "IMAGE", "RAW_ENCODINGS", "LazyImages", "decode_image", "image_payload"]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
RAW_ENCODINGS = {
    "rgb8": (3, False),
    "bgr8": (3, True),
    "rgba8": (4, False),
    "bgra8": (4, True),
    "mono8": (1, False),
    "8UC1": (1, False),
    "8UC3": (3, True),
}


def image_payload(msgtype: str, msg: Any) -> tuple:
    """What is kept of an image message until its frame is needed (no decoding while the bag is read)."""
    if msgtype == COMPRESSED_IMAGE:
        return ("compressed", msg.format, msg.data)
    return ("raw", msg.height, msg.width, msg.encoding, msg.step, msg.data)


class LazyImages(Mapping[str, np.ndarray]):
    """Camera frames kept as the messages' payloads (JPEG/PNG bytes or raw rows) until first read."""

    def __init__(self, bag: str, cams: dict[str, tuple[str, list[Any], np.ndarray]]) -> None:
        self._bag, self._cams = bag, cams
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            topic, payloads, idx = self._cams[name]
            frames = {
                int(i): decode_image(self._bag, topic, int(i), payloads[int(i)]) for i in np.unique(idx)
            }
            shapes = {f.shape for f in frames.values()}
            if len(shapes) > 1:
                raise ImageDecodeError(
                    self._bag,
                    f"image topic {topic!r}: frame size changes within the episode: {sorted(shapes)}",
                )
            self._cache[name] = np.stack([frames[int(i)] for i in idx])
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._cams)

    def __len__(self) -> int:
        return len(self._cams)


def decode_image(bag: str, topic: str, index: int, payload: tuple) -> np.ndarray:
    """uint8 (H, W, 3) RGB of a CompressedImage ``("compressed", format, bytes)`` or an Image payload."""
    if payload[0] == "compressed":
        _, fmt, data = payload
        if "compresseddepth" in fmt.lower().replace(" ", ""):
            raise ImageDecodeError(
                bag,
                f"image topic {topic!r}: format {fmt!r} (depth) is not supported; "
                f"supported: JPEG and PNG colour or mono images",
            )
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(io.BytesIO(bytes(data))) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise ImageDecodeError(
                bag, f"image topic {topic!r} message {index} (format {fmt!r}) does not decode: {exc}"
            ) from None
    _, h, w, encoding, step, data = payload
    if encoding not in RAW_ENCODINGS:
        raise ImageDecodeError(
            bag,
            f"image topic {topic!r}: encoding {encoding!r} is not supported; "
            f"supported: {sorted(RAW_ENCODINGS)}",
        )
    ch, bgr = RAW_ENCODINGS[encoding]
    buf = np.asarray(data, dtype=np.uint8).reshape(-1)
    if step < w * ch or buf.size < h * step:
        raise ImageDecodeError(
            bag,
            f"image topic {topic!r} message {index}: {buf.size} bytes do not hold "
            f"{h}x{w} {encoding} with step {step}",
        )
    img = buf[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if bgr else img)
