"""The one comparison of two images: the difference of two renders, as numbers and pictures
(``apit compare A B``, the main job, the studies and the tests all use it).

:func:`compare_images` is the entry point; :func:`differing_mask` is its pixel rule (which
pixels differ), also used alone where only the mask is wanted; :func:`difference_image` is
the red/grey picture of it. Hit-by-hit comparisons of ray queries are elsewhere
(:mod:`apit_ref.hit_compare` for the core, :mod:`.agreement` for backends on a render's rays).

``A`` is the image under test, ``B`` the reference: relMSE divides by ``B``, and CIEDE2000 and
FLIP take ``B`` as their reference. Either may be an EXR file (linear RGB, taken as it is), a
PNG/JPEG file (sRGB-encoded, decoded to linear with the sRGB curve), a NumPy array ``(H, W, C)``
of linear RGB, or anything ``numpy.asarray`` turns into one (a ``mi.TensorXf``, a
``mi.Bitmap``). Only the first three channels count (a single channel is repeated).

Files are read, per-pixel differences are taken, and the raw error maps are written with
OpenImageIO; CIEDE2000 is colour-science's, FLIP is NVIDIA's ``flip-evaluator``; the figures
are drawn with matplotlib. :data:`FORMULAS` states every number; the command line and the
report quote that same text.
"""
from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from . import images

#: relMSE's epsilon: keeps the ratio finite where the reference is black (the value used in
#: the denoising literature, e.g. Rousselle et al. 2011).
RELMSE_EPSILON = 1e-2
#: PSNR's peak value, in linear units (the white of the sRGB display range).
PSNR_PEAK = 1.0
#: Two renders of the same samples differ at a pixel when some channel differs by more than
#: ``TOLERANCE + RTOL * |reference|``. Rounding between backends that find the same hits stays
#: below 1e-5; one sample whose hit differs changes a pixel by about value / spp, far above.
TOLERANCE, RTOL = 1e-4, 1e-3

#: The formulas behind every number, as the command line prints them and the report quotes
#: them (Markdown).
FORMULAS = f"""\
Images A (under test) and B (reference) are linear RGB, H x W pixels, channels c = R, G, B;
sums run over all N = 3 H W pixel-channel values; T(x) = sRGB_encode(clamp(x, 0, 1)) is the
display tone map (IEC 61966-2-1 curve: 12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055),
i.e. what the PNG previews show.

- **relMSE** = (1/N) sum (A - B)^2 / (B^2 + eps), eps = {RELMSE_EPSILON:g} (on linear values).
- **RMSE** = sqrt((1/N) sum (A - B)^2) (on linear values).
- **PSNR** = 10 log10(peak^2 / MSE) dB, MSE = RMSE^2, peak = {PSNR_PEAK:g} (linear white);
  infinite (JSON `null`) for identical images.
- **CIEDE2000**: per pixel, Delta E00 (CIE 2000, kL = kC = kH = 1) between Lab(T(B)) and
  Lab(T(A)), Lab from the sRGB-encoded value through sRGB's decoding curve, sRGB primaries to
  XYZ (D65), XYZ to CIELAB with the D65 white (colour-science
  `RGB_to_XYZ(..., "sRGB", apply_cctf_decoding=True)`, `XYZ_to_Lab`, `delta_E(method="CIE
  2000")`); reported as the mean and the 95th percentile (linear interpolation) over pixels.
- **FLIP**: mean of NVIDIA's LDR-FLIP map (`flip-evaluator` 1.7, its default 67 pixels per degree)
  between T(B) (reference) and T(A), passed as sRGB-encoded floats.
- **differing fraction** = (number of pixels where max_c |A - B| > tol + rtol |B|) / (H W),
  tol = {TOLERANCE:g}, rtol = {RTOL:g} unless stated (the main job's rule: below it is float
  rounding between triangle tests that found the same hit).
"""


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """``T(x)``: clamp to [0, 1], then the sRGB transfer curve (float64)."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """The inverse of the sRGB transfer curve (float64), for PNG/JPEG inputs."""
    s = np.asarray(encoded, np.float64)
    return np.where(s <= 0.04045, s / 12.92, np.power((s + 0.055) / 1.055, 2.4))


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------

def _rgb(pixels: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(pixels, np.float64)
    if x.ndim == 2:
        x = x[..., None]
    if x.ndim != 3:
        raise ValueError(f"{what}: expected an (H, W, C) image, got shape {x.shape}")
    if x.shape[2] == 1:
        x = np.repeat(x, 3, axis=2)
    elif x.shape[2] == 2:
        raise ValueError(f"{what}: 2 channels (grey + alpha?) are not an RGB image")
    return np.ascontiguousarray(x[..., :3])


def load_linear(image, what: str = "image") -> tuple[np.ndarray, str]:
    """``(linear RGB float64 (H, W, 3), description)`` of a file path or an array."""
    if isinstance(image, (str, Path)):
        path = Path(image)
        if not path.is_file():
            raise FileNotFoundError(f"{what}: no such file {path}")
        buf = oiio.ImageBuf(str(path))
        if buf.has_error:
            raise OSError(f"{what}: OpenImageIO cannot read {path}: {buf.geterror()}")
        pixels = buf.get_pixels(oiio.FLOAT)
        space = buf.spec().get_string_attribute("oiio:ColorSpace").lower()
        encoded = "srgb" in space or path.suffix.lower() in (".png", ".jpg", ".jpeg")
        rgb = _rgb(pixels, what)
        return (srgb_decode(rgb) if encoded else rgb), str(path)
    return _rgb(image, what), "array"


def _buf(pixels: np.ndarray) -> oiio.ImageBuf:
    h, w, c = pixels.shape
    buf = oiio.ImageBuf(oiio.ImageSpec(w, h, c, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(0, w, 0, h, 0, 1, 0, c), np.ascontiguousarray(pixels, np.float32))
    return buf


def pixel_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A - B`` per pixel and channel, taken by OpenImageIO (``ImageBufAlgo.sub``), float64.

    OpenImageIO works in float32: differences of float32 renders are exact there."""
    diff = oiio.ImageBufAlgo.sub(_buf(a), _buf(b))
    if diff.has_error:
        raise RuntimeError(f"OpenImageIO could not subtract the images: {diff.geterror()}")
    return np.asarray(diff.get_pixels(oiio.FLOAT), np.float64)


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------

def _colour():
    # colour-science warns once that SciPy is absent; nothing used here needs SciPy.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def srgb_to_lab(encoded: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of sRGB-encoded values in [0, 1] (colour-science)."""
    colour = _colour()
    xyz = colour.RGB_to_XYZ(encoded, colour.RGB_COLOURSPACES["sRGB"], apply_cctf_decoding=True)
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    return colour.XYZ_to_Lab(xyz, illuminant=d65)


def delta_e2000(lab_reference: np.ndarray, lab_test: np.ndarray) -> np.ndarray:
    """CIEDE2000 between Lab arrays ``(..., 3)`` (colour-science, kL = kC = kH = 1)."""
    colour = _colour()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(colour.delta_E(lab_reference, lab_test, method="CIE 2000"),
                          np.float64)


def deltae2000_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel CIEDE2000 ``(H, W)`` between ``T(B)`` and ``T(A)`` of linear images."""
    return delta_e2000(srgb_to_lab(srgb_encode(b)), srgb_to_lab(srgb_encode(a)))


def flip_map(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """LDR-FLIP map ``(H, W)`` and its mean, reference ``T(B)``, test ``T(A)``."""
    import flip_evaluator

    ref = np.ascontiguousarray(srgb_encode(b), np.float32)
    test = np.ascontiguousarray(srgb_encode(a), np.float32)
    fmap, mean, _ = flip_evaluator.evaluate(ref, test, "LDR", inputsRGB=True, applyMagma=False)
    return np.asarray(fmap, np.float64).reshape(ref.shape[:2]), float(mean)


def differing_mask(image: np.ndarray, reference: np.ndarray, tolerance: float = TOLERANCE,
                   rtol: float = RTOL) -> np.ndarray:
    """``(H, W)`` bool: pixels where any channel differs beyond ``tolerance + rtol * |ref|``."""
    a, b = np.asarray(image, np.float64), np.asarray(reference, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {a.shape} vs {b.shape}")
    return np.any(np.abs(a - b) > tolerance + rtol * np.abs(b), axis=-1)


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


def compare_images(a, b, out_dir=None, tolerance: float = TOLERANCE, rtol: float = RTOL,
                   label_a: str = "A", label_b: str = "B", perceptual: bool = True) -> dict:
    """Compare image ``a`` (under test) with ``b`` (reference); see :data:`FORMULAS`.

    :param a, b: file paths (EXR linear; PNG/JPEG sRGB-decoded) or linear RGB arrays.
    :param out_dir: if given, write there ``error_map.png`` (false-colour CIEDE2000 and FLIP
        maps with colour bars), ``strip.png`` (A | B | difference), ``deltae2000.exr`` and
        ``flip.exr`` (the raw maps), ``compare.json`` and ``compare.md``.
    :param tolerance, rtol: a pixel differs when a channel differs by more than
        ``tolerance + rtol * |B|`` (:func:`differing_mask`).
    :param perceptual: ``False`` leaves out CIEDE2000 and FLIP (their keys are ``None``) for
        callers that only need the pixel figures, many times over (the tests); not with
        ``out_dir``, whose pictures are those maps.
    :returns: ``relmse``, ``rmse``, ``psnr`` (``inf`` for identical images),
        ``deltae2000_mean``, ``deltae2000_p95``, ``flip_mean``, ``differing_fraction``,
        ``differing_pixels``, ``pixels``, ``max_abs_diff``, the constants used, the inputs,
        and ``files`` (what was written; empty without ``out_dir``).
    """
    if out_dir is not None and not perceptual:
        raise ValueError("compare_images: out_dir writes the CIEDE2000 and FLIP maps; "
                         "it needs perceptual=True")
    A, src_a = load_linear(a, "A")
    B, src_b = load_linear(b, "B")
    if A.shape != B.shape:
        raise ValueError(f"the images differ in size: A is {A.shape[1]}x{A.shape[0]}, "
                         f"B is {B.shape[1]}x{B.shape[0]}")
    diff = pixel_difference(A, B)
    mse = float(np.mean(diff ** 2))
    de = deltae2000_map(A, B) if perceptual else None
    fmap, flip_mean = flip_map(A, B) if perceptual else (None, None)
    differing = differing_mask(A, B, tolerance, rtol)
    h, w = A.shape[:2]
    result = {
        "relmse": float(np.mean(diff ** 2 / (B ** 2 + RELMSE_EPSILON))),
        "rmse": float(np.sqrt(mse)),
        "psnr": float("inf") if mse == 0.0 else float(10.0 * np.log10(PSNR_PEAK ** 2 / mse)),
        "deltae2000_mean": None if de is None else float(de.mean()),
        "deltae2000_p95": None if de is None else float(np.percentile(de, 95)),
        "flip_mean": flip_mean,
        "differing_fraction": float(differing.mean()),
        "differing_pixels": int(differing.sum()),
        "pixels": int(differing.size),
        "max_abs_diff": float(np.abs(diff).max()),
        "width": w, "height": h,
        "a": src_a, "b": src_b, "label_a": label_a, "label_b": label_b,
        "relmse_epsilon": RELMSE_EPSILON, "psnr_peak": PSNR_PEAK,
        "tolerance": float(tolerance), "rtol": float(rtol),
        "tone_map": "clamp to [0, 1], then sRGB encoding (CIEDE2000, FLIP, pictures)",
        "files": {},
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        images.write_exr(out / "deltae2000.exr", de[..., None])
        images.write_exr(out / "flip.exr", fmap[..., None])
        files = {"error_map": "error_map.png", "strip": "strip.png",
                 "deltae2000_exr": "deltae2000.exr", "flip_exr": "flip.exr",
                 "json": "compare.json", "markdown": "compare.md"}
        _error_map_figure(out / files["error_map"], de, fmap, result)
        _strip_figure(out / files["strip"], A, B, diff, differing, result)
        result["files"] = {k: str(out / v) for k, v in files.items()}
        (out / files["json"]).write_text(json.dumps(to_json(result), indent=2) + "\n")
        write_markdown(result, out / files["markdown"])
    return result


def to_json(result: dict) -> dict:
    """``result`` with JSON-safe numbers (an infinite PSNR becomes ``None``)."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
            for k, v in result.items()}


# --------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _error_map_figure(path: Path, de: np.ndarray, fmap: np.ndarray, r: dict) -> None:
    plt = _pyplot()
    h, w = de.shape
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 4.2 * h / w + 0.6), constrained_layout=True)
    # A fixed FLIP scale (0..1, its range) and a Delta E scale that starts at 0 make maps of
    # different comparisons readable side by side; vmax at least 1 keeps noise-free maps dark.
    p995 = float(np.percentile(de, 99.5))
    de_label = "Delta E00" + (" (scale clipped at the 99.5th percentile)" if p995 > 1.0 else "")
    for ax, data, vmax, title, cmap, label in (
            (axes[0], de, max(p995, 1.0), f"CIEDE2000 (mean {r['deltae2000_mean']:.3g}, "
                                          f"p95 {r['deltae2000_p95']:.3g})", "viridis", de_label),
            (axes[1], fmap, 1.0, f"LDR-FLIP (mean {r['flip_mean']:.3g})", "magma", "FLIP")):
        im = ax.imshow(data, cmap=cmap, vmin=0.0, vmax=vmax, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.set_axis_off()
        fig.colorbar(im, ax=ax, shrink=0.85, label=label)
    fig.suptitle(f"{r['label_a']} vs {r['label_b']} (reference)", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _strip_figure(path: Path, A, B, diff, differing, r: dict) -> None:
    plt = _pyplot()
    h, w = A.shape[:2]
    d = np.abs(diff).max(axis=-1)
    scale = max(float(d.max()), 1e-6)
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 4.0 * h / w + 0.6), constrained_layout=True)
    axes[0].imshow(srgb_encode(A), interpolation="nearest")
    axes[0].set_title(f"A: {r['label_a']}", fontsize=9)
    axes[1].imshow(srgb_encode(B), interpolation="nearest")
    axes[1].set_title(f"B: {r['label_b']} (reference)", fontsize=9)
    im = axes[2].imshow(d, cmap="inferno", vmin=0.0, vmax=scale, interpolation="nearest")
    ys, xs = np.nonzero(differing)
    if len(xs):
        axes[2].scatter(xs, ys, s=14, facecolors="none", edgecolors="cyan", linewidths=0.8)
    axes[2].set_title(f"|A - B| (max over channels; {r['differing_pixels']} differing "
                      f"pixels circled)", fontsize=9)
    for ax in axes:
        ax.set_axis_off()
    fig.colorbar(im, ax=axes[2], shrink=0.85, label="linear difference")
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# Text
# --------------------------------------------------------------------------------------

def _num(x, fmt=".4g"):
    if x is None:
        return "-"
    return "inf" if isinstance(x, float) and np.isinf(x) else format(x, fmt)


def table_rows(results: list[dict]) -> list[str]:
    """Markdown table of several comparisons (one row each)."""
    lines = ["| A | B (reference) | relMSE | RMSE | PSNR dB | dE00 mean | dE00 p95 | FLIP "
             "| differing pixels |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(
            f"| {r['label_a']} | {r['label_b']} | {_num(r['relmse'], '.3e')} | "
            f"{_num(r['rmse'], '.3e')} | {_num(r['psnr'], '.2f')} | "
            f"{_num(r['deltae2000_mean'], '.3g')} | {_num(r['deltae2000_p95'], '.3g')} | "
            f"{_num(r['flip_mean'], '.3g')} | {r['differing_pixels']} / {r['pixels']} "
            f"({r['differing_fraction']:.2e}) |")
    return lines


def markdown(results, md_dir, title: str | None = None, intro: str | None = None) -> str:
    """A Markdown section on one or several comparisons (a table row and the two pictures
    each), image links relative to ``md_dir``, the formulas at the end."""
    results = [results] if isinstance(results, dict) else list(results)
    first = results[0]
    lines = [f"# {title or 'Comparison: ' + first['label_a'] + ' vs ' + first['label_b']}", ""]
    if intro:
        lines += [intro, ""]
    for r in results:
        lines.append(f"- {r['label_a']}: A = `{r['a']}`, B = `{r['b']}` (reference), "
                     f"{r['width']}x{r['height']} pixels")
    lines += ["", "Written by `apit compare` (`plugin/comparison/image_metrics.py`).", ""]
    lines += table_rows(results)
    for r in results:
        if not r["files"]:
            continue
        rel = {k: Path(os.path.relpath(v, md_dir)).as_posix() for k, v in r["files"].items()}
        lines += ["", f"**{r['label_a']} vs {r['label_b']}**: A | B | difference, then the "
                      f"CIEDE2000 and FLIP maps (raw maps: [{rel['deltae2000_exr']}]"
                      f"({rel['deltae2000_exr']}), [{rel['flip_exr']}]({rel['flip_exr']})).", "",
                  f"![{r['label_a']} | {r['label_b']} | difference]({rel['strip']})", "",
                  f"![error maps {r['label_a']} vs {r['label_b']}]({rel['error_map']})"]
    lines += ["", "How measured:", "", FORMULAS]
    return "\n".join(lines) + "\n"


def write_markdown(results, path, title: str | None = None, intro: str | None = None) -> Path:
    """Write :func:`markdown` of ``results`` to ``path`` (links relative to its folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(markdown(results, path.parent, title, intro))
    return path


def summary(result: dict) -> str:
    """Human-readable lines for the command line."""
    r = result
    return "\n".join([
        f"A {r['a']}  vs  B {r['b']} (reference), {r['width']}x{r['height']}",
        f"  relMSE             {_num(r['relmse'], '.6e')}   (eps {r['relmse_epsilon']:g})",
        f"  RMSE               {_num(r['rmse'], '.6e')}",
        f"  PSNR               {_num(r['psnr'], '.3f')} dB   (peak {r['psnr_peak']:g})",
        f"  CIEDE2000 mean     {_num(r['deltae2000_mean'], '.6f')}",
        f"  CIEDE2000 p95      {_num(r['deltae2000_p95'], '.6f')}",
        f"  FLIP mean (LDR)    {_num(r['flip_mean'], '.6f')}",
        f"  differing pixels   {r['differing_pixels']} / {r['pixels']} "
        f"({r['differing_fraction']:.3e}; tol {r['tolerance']:g} + {r['rtol']:g} |B|)",
        f"  max |A - B|        {_num(r['max_abs_diff'], '.6e')}",
    ] + ([f"  wrote {', '.join(sorted(r['files'].values()))}"] if r["files"] else []))
