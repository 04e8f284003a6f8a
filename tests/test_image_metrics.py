"""``apit compare``: every metric against an answer known without the code under test.

Identical images give zero error; a constant offset d gives RMSE = d, PSNR = -20 log10 d and a
relMSE computed by hand; k perturbed pixels give a differing fraction of k / (H W);
CIEDE2000 reproduces the 34 pairs of Sharma, Wu & Dalal (2005), Table 1, to 1e-4, and
black vs white through the whole sRGB -> Lab path gives 100; FLIP equals NVIDIA's tool
reading the same images as PNG files itself.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant)

import json

import numpy as np
import pytest

from apit_mitsuba.comparison import image_metrics as metrics
from apit_mitsuba.comparison import images
from apit_mitsuba.cli import main as cli_main

#: Sharma, Wu, Dalal, "The CIEDE2000 color-difference formula: implementation notes,
#: supplementary test data, and mathematical observations", Color Res. Appl. 30 (2005),
#: Table 1: L1 a1 b1, L2 a2 b2, published dE00 (4 decimals).
SHARMA_2005 = """\
50.0000 2.6772 -79.7751 50.0000 0.0000 -82.7485 2.0425
50.0000 3.1571 -77.2803 50.0000 0.0000 -82.7485 2.8615
50.0000 2.8361 -74.0200 50.0000 0.0000 -82.7485 3.4412
50.0000 -1.3802 -84.2814 50.0000 0.0000 -82.7485 1.0000
50.0000 -1.1848 -84.8006 50.0000 0.0000 -82.7485 1.0000
50.0000 -0.9009 -85.5211 50.0000 0.0000 -82.7485 1.0000
50.0000 0.0000 0.0000 50.0000 -1.0000 2.0000 2.3669
50.0000 -1.0000 2.0000 50.0000 0.0000 0.0000 2.3669
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0009 7.1792
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0010 7.1792
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0011 7.2195
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0012 7.2195
50.0000 -0.0010 2.4900 50.0000 0.0009 -2.4900 4.8045
50.0000 -0.0010 2.4900 50.0000 0.0010 -2.4900 4.8045
50.0000 -0.0010 2.4900 50.0000 0.0011 -2.4900 4.7461
50.0000 2.5000 0.0000 50.0000 0.0000 -2.5000 4.3065
50.0000 2.5000 0.0000 73.0000 25.0000 -18.0000 27.1492
50.0000 2.5000 0.0000 61.0000 -5.0000 29.0000 22.8977
50.0000 2.5000 0.0000 56.0000 -27.0000 -3.0000 31.9030
50.0000 2.5000 0.0000 58.0000 24.0000 15.0000 19.4535
50.0000 2.5000 0.0000 50.0000 3.1736 0.5854 1.0000
50.0000 2.5000 0.0000 50.0000 3.2972 0.0000 1.0000
50.0000 2.5000 0.0000 50.0000 1.8634 0.5757 1.0000
50.0000 2.5000 0.0000 50.0000 3.2592 0.3350 1.0000
60.2574 -34.0099 36.2677 60.4626 -34.1751 39.4387 1.2644
63.0109 -31.0961 -5.8663 62.8187 -29.7946 -4.0864 1.2630
61.2901 3.7196 -5.3901 61.4292 2.2480 -4.9620 1.8731
35.0831 -44.1164 3.7933 35.0232 -40.0716 1.5901 1.8645
22.7233 20.0904 -46.6940 23.0331 14.9730 -42.5619 2.0373
36.4612 47.8580 18.3852 36.2715 50.5065 21.2231 1.4146
90.8027 -2.0831 1.4410 91.1528 -1.6435 0.0447 1.4441
90.9257 -0.5406 -0.9208 88.6381 -0.8985 -0.7239 1.5381
6.7747 -0.2908 -2.4247 5.8714 -0.0985 -2.2286 0.6377
2.0776 0.0795 -1.1350 0.9033 -0.0636 -0.5514 0.9082
"""

KEYS = ("relmse", "rmse", "psnr", "deltae2000_mean", "deltae2000_p95", "flip_mean",
        "differing_fraction")


def two_level_image(h=16, w=24, low=0.2, high=0.6):
    """Left half ``low``, right half ``high`` in every channel (float32, linear)."""
    img = np.full((h, w, 3), low, np.float32)
    img[:, w // 2:] = high
    return img


def test_identical_images_have_zero_error():
    """Every error is 0, PSNR is infinite (null in JSON), no pixel differs."""
    a = np.random.default_rng(1).random((20, 30, 3)).astype(np.float32)
    r = metrics.compare_images(a, a.copy())
    for k in ("relmse", "rmse", "deltae2000_mean", "deltae2000_p95", "flip_mean",
              "differing_fraction", "max_abs_diff"):
        assert r[k] == 0.0, k
    assert r["psnr"] == float("inf")
    assert metrics.to_json(r)["psnr"] is None


@pytest.mark.parametrize("d", [0.01, 0.05])
def test_constant_offset_gives_the_hand_computed_numbers(d):
    """A = B + d on an image that is 0.2 on the left half and 0.6 on the right half:
    RMSE = d, PSNR = 10 log10(1 / d^2), relMSE = d^2 (1/(0.2^2 + eps) + 1/(0.6^2 + eps)) / 2,
    every pixel differs (d > 1e-4 + 1e-3 * 0.6), none with tolerance 2 d."""
    b = two_level_image()
    a = b + np.float32(d)
    r = metrics.compare_images(a, b)
    eps = 1e-2
    relmse = d * d * (1 / (0.2 ** 2 + eps) + 1 / (0.6 ** 2 + eps)) / 2
    assert r["rmse"] == pytest.approx(d, rel=1e-5)
    assert r["psnr"] == pytest.approx(10 * np.log10(1 / d ** 2), abs=1e-3)
    assert r["relmse"] == pytest.approx(relmse, rel=1e-5)
    assert r["differing_fraction"] == 1.0
    assert metrics.compare_images(a, b, tolerance=2 * d)["differing_fraction"] == 0.0
    # The offset is visible but small: a few dE00 units, nowhere near black vs white.
    assert 0.0 < r["deltae2000_mean"] < 10.0 and 0.0 < r["flip_mean"] < 0.5


def test_psnr_of_a_known_offset_is_40_db():
    """d = 0.01 everywhere: MSE = 1e-4, so PSNR = 40 dB exactly (peak 1)."""
    b = np.full((8, 8, 3), 0.5, np.float32)
    assert metrics.compare_images(b + np.float32(0.01), b)["psnr"] == pytest.approx(40.0, abs=1e-3)


def test_differing_fraction_counts_perturbed_pixels():
    """k of H W pixels changed in one channel by 0.1: fraction k / (H W); a change below
    the tolerance (5e-5 < 1e-4 + 1e-3 * 0.2) counts for nothing."""
    b = two_level_image(10, 20)
    a = b.copy()
    rows, cols = [0, 3, 7, 9, 9], [1, 19, 4, 0, 10]
    a[rows, cols, 1] += 0.1
    a[5, 5, 0] += 5e-5
    r = metrics.compare_images(a, b)
    assert r["differing_pixels"] == 5
    assert r["differing_fraction"] == pytest.approx(5 / 200)
    assert r["max_abs_diff"] == pytest.approx(0.1, rel=1e-5)


def test_one_pixel_rule_with_or_without_the_perceptual_metrics(tmp_path):
    """The same perturbed pixels: ``differing_mask`` marks exactly them, and
    ``compare_images(perceptual=False)`` (what the tests and the main job's quick figures
    use) gives the same pixel figures as the full comparison, without CIEDE2000 / FLIP;
    pictures need the perceptual maps, so ``out_dir`` without them is refused."""
    b = two_level_image(10, 20)
    a = b.copy()
    rows, cols = [0, 3, 7], [1, 19, 4]
    a[rows, cols, 2] += 0.05
    mask = metrics.differing_mask(a, b)
    assert sorted(zip(*np.nonzero(mask))) == sorted(zip(rows, cols))
    full, quick = metrics.compare_images(a, b), metrics.compare_images(a, b, perceptual=False)
    for k in ("differing_pixels", "differing_fraction", "max_abs_diff", "rmse", "relmse",
              "psnr"):
        assert quick[k] == full[k], k
    assert quick["deltae2000_mean"] is None and quick["flip_mean"] is None
    assert full["deltae2000_mean"] > 0
    with pytest.raises(ValueError, match="perceptual"):
        metrics.compare_images(a, b, out_dir=tmp_path, perceptual=False)
    # The picture of the rule marks the same pixels red.
    red = np.all(metrics.difference_image(a, b) == (1.0, 0.0, 0.0), axis=-1)
    np.testing.assert_array_equal(red, mask)


def test_ciede2000_matches_sharma_wu_dalal_2005():
    """All 34 pairs of the published test table, to 1e-4 (the table's rounding is 5e-5)."""
    t = np.array([[float(x) for x in line.split()] for line in SHARMA_2005.splitlines()])
    assert t.shape == (34, 7)
    de = metrics.delta_e2000(t[:, :3], t[:, 3:6])
    np.testing.assert_allclose(de, t[:, 6], atol=1e-4, rtol=0)
    # The formula is symmetric for these pairs (pairs 7 and 8 are one pair swapped).
    np.testing.assert_allclose(metrics.delta_e2000(t[:, 3:6], t[:, :3]), t[:, 6], atol=1e-4)


def test_lab_path_grey_and_black_vs_white():
    """Linear grey 0.18 has Y = 0.18, so L* = 116 * 0.18^(1/3) - 16 and a* = b* = 0;
    black vs white through linear -> sRGB -> Lab: at mean L' = 50, S_L = 1, so dE00 = 100;
    10 of 100 pixels white-vs-black: mean 10, 95th percentile 100."""
    lab = metrics.srgb_to_lab(metrics.srgb_encode(np.array([0.18, 0.18, 0.18])))
    assert lab[0] == pytest.approx(116 * 0.18 ** (1 / 3) - 16, abs=1e-3)
    assert abs(lab[1]) < 1e-2 and abs(lab[2]) < 1e-2
    b = np.zeros((10, 10, 3), np.float32)
    a = b.copy()
    a[0] = 1.0                               # one row of 10 white pixels
    r = metrics.compare_images(a, b)
    assert r["deltae2000_mean"] == pytest.approx(10.0, abs=1e-3)
    assert r["deltae2000_p95"] == pytest.approx(100.0, abs=1e-2)
    white = metrics.deltae2000_map(np.ones((1, 1, 3)), np.zeros((1, 1, 3)))
    assert white[0, 0] == pytest.approx(100.0, abs=1e-2)


def test_flip_equals_nvidias_tool_reading_the_png_files(tmp_path):
    """Our FLIP (tone map, then LDR-FLIP on floats) equals ``flip_evaluator`` given the two
    8-bit sRGB PNG files, which it loads itself."""
    import flip_evaluator

    rng = np.random.default_rng(3)
    b = rng.random((32, 32, 3)).astype(np.float32) ** 2
    a = np.clip(b + rng.normal(0, 0.05, b.shape), 0, 1).astype(np.float32)
    images.write_png(tmp_path / "a.png", a)
    images.write_png(tmp_path / "b.png", b)
    _, theirs, _ = flip_evaluator.evaluate(str(tmp_path / "b.png"), str(tmp_path / "a.png"),
                                           "LDR")
    ours = metrics.compare_images(tmp_path / "a.png", tmp_path / "b.png")["flip_mean"]
    assert ours == pytest.approx(theirs, rel=1e-4)
    assert 0.01 < ours < 1.0


def test_files_exr_and_png_and_errors(tmp_path):
    """EXR is taken as linear (zero error against the array it came from); PNG is decoded
    with the sRGB curve (within 8-bit rounding of the linear image); sizes must match."""
    a = np.random.default_rng(4).random((12, 16, 3)).astype(np.float32)
    images.write_exr(tmp_path / "a.exr", a)
    images.write_png(tmp_path / "a.png", a)
    assert metrics.compare_images(tmp_path / "a.exr", a)["rmse"] == 0.0
    png, _ = metrics.load_linear(tmp_path / "a.png")
    assert np.abs(metrics.srgb_encode(png) - metrics.srgb_encode(a)).max() <= 0.5 / 255 + 1e-6
    assert metrics.compare_images(tmp_path / "a.png", tmp_path / "a.exr")["deltae2000_p95"] < 1.0
    with pytest.raises(ValueError, match="differ in size"):
        metrics.compare_images(a, a[:, :8])
    with pytest.raises(FileNotFoundError):
        metrics.compare_images(tmp_path / "none.exr", a)


def test_cli_json_pictures_and_markdown(tmp_path, capsys):
    """``apit compare A B --json -o DIR --markdown F`` prints one object with the issue's
    keys and the function's values, and writes readable pictures and a Markdown section
    whose links resolve."""
    b = two_level_image(32, 48)
    a = b.copy()
    a[4:8, 10:20] += 0.3
    images.write_exr(tmp_path / "a.exr", a)
    images.write_exr(tmp_path / "b.exr", b)
    out, md = tmp_path / "cmp", tmp_path / "compare_test.md"
    rc = cli_main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "b.exr"), "--json",
                   "-o", str(out), "--markdown", str(md)])
    assert rc == 0
    obj = json.loads(capsys.readouterr().out)
    ref = metrics.compare_images(a, b)
    for k in KEYS:
        assert obj[k] == pytest.approx(ref[k], rel=1e-9), k
    assert obj["differing_pixels"] == 40
    for name in ("error_map.png", "strip.png", "deltae2000.exr", "flip.exr", "compare.json",
                 "compare.md"):
        assert (out / name).is_file(), name
    for name in ("error_map.png", "strip.png"):
        px = images.read_image(out / name)
        assert px.shape[0] > 100 and px.shape[1] > 300 and px.std() > 0.01
    np.testing.assert_allclose(images.read_image(out / "deltae2000.exr")[..., 0],
                               metrics.deltae2000_map(a, b), rtol=1e-6, atol=1e-6)
    text = md.read_text()
    assert "cmp/strip.png" in text and "cmp/error_map.png" in text and metrics.FORMULAS in text
    assert cli_main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "none.exr")]) == 1


def test_differing_mask_threshold_is_the_stated_one():
    """The rule as documented, per pixel: a channel differs when |A - B| > 1e-4 + 1e-3 |B|,
    with |B| that pixel's own reference value (not the image's largest). Pixels of values
    from 0 to 50 in one image, each changed by 0.9x or 1.1x its own threshold: exactly the
    1.1x ones differ. Guards the threshold's size (a 10x looser rule would hide a sample
    that lost its hit at 32 spp) and its locality (a global rtol * max|B| hides dark pixels
    next to a bright light)."""
    rng = np.random.default_rng(5)
    b = rng.choice([0.0, 0.003, 0.05, 0.4, 1.0, 7.0, 50.0], size=(12, 16, 3)).astype(np.float64)
    threshold = 1e-4 + 1e-3 * np.abs(b)           # the documented rule, written out
    above = rng.uniform(size=b.shape[:2]) < 0.5
    channel = rng.integers(0, 3, b.shape[:2])
    a = b.copy()
    ii, jj = np.indices(b.shape[:2])
    factor = np.where(above, 1.1, 0.9)
    sign = rng.choice([-1.0, 1.0], b.shape[:2])
    a[ii, jj, channel] += sign * factor * threshold[ii, jj, channel]
    mask = metrics.differing_mask(a, b)
    np.testing.assert_array_equal(mask, above)
    assert metrics.compare_images(a, b, perceptual=False)["differing_pixels"] == int(above.sum())
