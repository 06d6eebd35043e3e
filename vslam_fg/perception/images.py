"""Read images from disk as numpy arrays (cv2 is imported here, lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import FormatError


def read_gray(path: str | Path) -> NDArray[np.uint8]:
    """Read an image file as an (H, W) uint8 grayscale array.

    Raises:
        FormatError: the file is missing or not an image OpenCV can decode.
    """
    import cv2

    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FormatError(p, "not a readable image (missing, truncated or unknown format)")
    return np.asarray(img, dtype=np.uint8)


def decode_image(data: bytes) -> NDArray[np.uint8] | None:
    """Decode an encoded image (PNG, JPEG) as stored: (H, W) gray or (H, W, 3) BGR, uint8.

    Returns:
        The pixels, or None when the bytes are no image OpenCV can decode, or decode to
        something else than 8-bit gray or 3-channel colour (16-bit, alpha).
    """
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size == 0:
        return None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8:
        return None
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        return None
    return np.ascontiguousarray(img, dtype=np.uint8)


def encode_png(image: NDArray[np.uint8]) -> bytes:
    """Encode a uint8 (H, W) gray or (H, W, 3) BGR image as PNG bytes (lossless).

    Raises:
        ValueError: OpenCV could not encode the array.
    """
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"could not encode a {image.shape} {image.dtype} image as PNG")
    return bytes(buf.tobytes())


def undistort(
    image: NDArray[np.uint8], k: NDArray[np.float64], dist: NDArray[np.float64]
) -> NDArray[np.uint8]:
    """Remove lens distortion (OpenCV's radial-tangential model), keeping the intrinsics ``k``.

    Args:
        image: (H, W) or (H, W, 3) uint8 pixels.
        k: (3, 3) camera matrix; also the camera matrix of the output.
        dist: (4,), (5,), (8,), (12,) or (14,) coefficients ``k1 k2 p1 p2 [k3 ...]`` (ROS
            ``plumb_bob`` and ``rational_polynomial``).

    Returns:
        The undistorted image, same shape (bilinear interpolation; pixels that map outside
        the source are 0).
    """
    import cv2

    out = cv2.undistort(image, k, dist, None, k)
    return np.asarray(out, dtype=np.uint8)
