"""Camera frame codecs of episode logs: lossless PNG out, PNG or JPEG in (OpenCV, else Pillow)."""

from __future__ import annotations

import functools
import io

import numpy as np

__all__ = ["decode_image", "encode_png"]


@functools.cache
def _cv2():
    """OpenCV if installed (the fast codec), else None; looked up once, not per frame."""
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def encode_png(rgb: np.ndarray) -> bytes:
    """Lossless PNG of an RGB uint8 (H, W, 3) frame: OpenCV if installed (fast), else Pillow."""
    cv2 = _cv2()
    if cv2 is not None:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError(f"cannot PNG-encode a frame of shape {rgb.shape}")
        return buf.tobytes()
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a PNG or JPEG frame; ValueError if it does not decode."""
    cv2 = _cv2()
    if cv2 is not None:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError("not a decodable PNG/JPEG image")
        return np.ascontiguousarray(bgr[..., ::-1])
    from PIL import Image

    try:
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"not a decodable PNG/JPEG image: {exc}") from None
