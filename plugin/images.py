"""Image files and image comparison (OpenImageIO for all I/O).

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


# --------------------------------------------------------------------------------------
# Comparison
# --------------------------------------------------------------------------------------

#: Two renders of the same samples differ at a pixel when some channel differs by more than
#: ``ATOL + RTOL * |reference|``. Rounding between backends that find the same hits stays
#: below 1e-5; one sample whose hit differs changes a pixel by about value / spp, far above.
ATOL, RTOL = 1e-4, 1e-3


def differing_mask(image: np.ndarray, reference: np.ndarray, atol: float = ATOL,
                   rtol: float = RTOL) -> np.ndarray:
    """``(H, W)`` bool: pixels where any channel differs beyond ``atol + rtol * |ref|``."""
    a, b = np.asarray(image, np.float64), np.asarray(reference, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {a.shape} vs {b.shape}")
    return np.any(np.abs(a - b) > atol + rtol * np.abs(b), axis=-1)


def compare(image: np.ndarray, reference: np.ndarray, atol: float = ATOL,
            rtol: float = RTOL) -> dict:
    """Differing-pixel fraction and count, max abs / RMS difference, relative RMSE."""
    a, b = np.asarray(image, np.float64), np.asarray(reference, np.float64)
    mask = differing_mask(a, b, atol, rtol)
    diff = a - b
    return {
        "differing_pixels": int(mask.sum()),
        "pixels": int(mask.size),
        "differing_fraction": float(mask.mean()),
        "max_abs_diff": float(np.abs(diff).max()),
        "rms_diff": float(np.sqrt(np.mean(diff ** 2))),
        "relative_rmse": float(np.sqrt(np.mean(diff ** 2)) / max(np.sqrt(np.mean(b ** 2)), 1e-30)),
        "atol": atol, "rtol": rtol,
    }


def difference_image(image: np.ndarray, reference: np.ndarray, scale: float | None = None
                     ) -> np.ndarray:
    """A visible map of ``|image - reference|`` (max over channels), as a grey RGB image
    scaled so that ``scale`` (default: the largest difference, at least 1e-6) is white;
    differing pixels (see :func:`differing_mask`) are marked red."""
    d = np.abs(np.asarray(image, np.float64) - np.asarray(reference, np.float64)).max(axis=-1)
    s = scale if scale is not None else max(float(d.max()), 1e-6)
    g = np.clip(d / s, 0, 1)
    out = np.stack([g, g, g], axis=-1)
    out[differing_mask(image, reference)] = (1.0, 0.0, 0.0)
    return out.astype(np.float32)
