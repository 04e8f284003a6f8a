"""Image files (OpenImageIO for all I/O); comparing two images is :mod:`.image_metrics`.

Images are ``(H, W, 3)`` float32 arrays of linear RGB. EXR keeps them as they are; PNG gets
the sRGB transfer curve, clipped to [0, 1], 8 bits.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio


def _write(path: Path, pixels: np.ndarray, fmt, metadata: dict | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    if metadata:
        spec.attribute("ImageDescription", json.dumps(metadata, sort_keys=True))
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"OpenImageIO cannot write {path}: {oiio.geterror()}")
    try:
        if not out.open(str(path), spec):
            raise OSError(f"OpenImageIO cannot open {path}: {out.geterror()}")
        if not out.write_image(np.ascontiguousarray(pixels)):
            raise OSError(f"OpenImageIO failed writing {path}: {out.geterror()}")
    finally:
        out.close()


def write_exr(path, image: np.ndarray, metadata: dict | None = None) -> None:
    """Linear float32 RGB EXR; ``metadata`` goes into the ImageDescription as JSON."""
    _write(Path(path), np.asarray(image, np.float32), oiio.FLOAT, metadata)


def to_srgb8(image: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(image, np.float64), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def write_png(path, image: np.ndarray) -> None:
    """8-bit sRGB PNG of a linear image (values above 1 clip)."""
    _write(Path(path), to_srgb8(image), oiio.UINT8)


def read_image(path) -> np.ndarray:
    """An image file as float32 ``(H, W, C)``."""
    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise OSError(f"OpenImageIO cannot read {path}: {buf.geterror()}")
    return np.asarray(buf.get_pixels(oiio.FLOAT), np.float32)
