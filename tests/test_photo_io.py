"""Photographs as fit targets: every format read back at full depth (fixtures from writers other
than the reader's library where there is one: OpenCV for PNG and TIFF, a few lines of zlib for
grey+alpha PNG, OpenEXR for EXR), the sRGB curve at known points, negative and saturated
targets, masks from alpha, and each bad input's one-line error, through the CLI too."""

from __future__ import annotations

import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import pytest
import tifffile

from glasspt.cli import main
from glasspt.errors import ImageError, UsageError
from glasspt.inverse.config import FitConfig
from glasspt.inverse.inputs import load_mask, load_target, target_from_array
from glasspt.inverse.views import View
from glasspt.io.exr import write_exr
from glasspt.io.image import read_image
from glasspt.io.png import linear_to_srgb8, write_png16
from glasspt.io.srgb import srgb_decode, srgb_encode

SCENE1 = Path(__file__).resolve().parent.parent / "scenes" / "scene1.toml"
H, W = 4, 8


def pattern16() -> np.ndarray:
    """(H, W, 4) uint16 codes whose low bytes matter: 0, 1, 257, 65534, 65535 and a ramp, a
    different arrangement in each channel (so a swapped channel shows)."""
    base = np.concatenate([[0, 1, 257, 65534, 65535], np.linspace(2, 65533, H * W - 5).round()])
    return np.stack([np.roll(base, 7 * c) for c in range(4)], axis=-1).reshape(H, W, 4).astype(np.uint16)


def png_bytes(a: np.ndarray, colour_type: int) -> bytes:
    """A PNG from (H, W, S) uint8/uint16 samples, written here with zlib (no image library)."""
    depth = 16 if a.dtype == np.uint16 else 8
    h, w = a.shape[:2]
    rows = np.ascontiguousarray(a.astype(">u2" if depth == 16 else np.uint8)).reshape(h, -1).view(np.uint8)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


def write_raw_exr(path: Path, channels: dict[str, np.ndarray]) -> Path:
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 dict(channels)).write(str(path))  # a copy: OpenEXR turns the values into Channels
    return path


def cv2_write(path: Path, a: np.ndarray) -> Path:
    """OpenCV takes BGR(A): reverse the colour channels so the file holds RGB(A) = ``a``."""
    b = a
    if a.ndim == 3 and a.shape[2] == 3:
        b = a[:, :, ::-1]
    elif a.ndim == 3 and a.shape[2] == 4:
        b = a[:, :, [2, 1, 0, 3]]
    assert cv2.imwrite(str(path), np.ascontiguousarray(b))
    return path


# (name, channels, sample format): the file holds pattern16()'s first `channels` channels
INTEGER_CASES = [(f"{kind}{bits}_{layout}", kind, bits, layout)
                 for kind in ("png", "tif") for bits in (8, 16) for layout in ("grey", "rgb", "rgba")]


@pytest.mark.parametrize("name, kind, bits, layout", INTEGER_CASES + [("png16_greyalpha", "png", 16, "ga"),
                                                                       ("png8_greyalpha", "png", 8, "ga")])
def test_integer_images_read_at_full_depth(name, kind, bits, layout, tmp_path):
    codes = pattern16() if bits == 16 else (pattern16() >> 8).astype(np.uint8)
    top = 65535.0 if bits == 16 else 255.0
    n = {"grey": 1, "ga": 2, "rgb": 3, "rgba": 4}[layout]
    a = codes[:, :, :n]
    path = tmp_path / f"{name}.{kind}"
    if layout == "ga":
        path.write_bytes(png_bytes(a, 4))  # colour type 4: grey + alpha (OpenCV cannot write it)
    else:
        cv2_write(path, a[:, :, 0] if n == 1 else a)
    img = read_image(path)
    assert img.sample_format == f"uint{bits}" and img.is_integer and img.size == (W, H)
    colour = a[:, :, :1] if n in (1, 2) else a[:, :, :3]
    assert img.pixels.dtype == np.float32 and img.pixels.shape == colour.shape
    np.testing.assert_allclose(img.pixels * top, colour, rtol=0, atol=0.5 * top / 65535 if bits == 16 else 1e-3)
    np.testing.assert_array_equal(np.round(img.pixels.astype(np.float64) * top), colour)
    if n in (2, 4):
        assert img.alpha is not None
        np.testing.assert_array_equal(np.round(img.alpha.astype(np.float64) * top), a[:, :, -1])
    else:
        assert img.alpha is None


@pytest.mark.parametrize("layout", ["grey", "rgb", "rgba"])
def test_float32_tiff_reads_as_stored(layout, tmp_path):
    n = {"grey": 1, "rgb": 3, "rgba": 4}[layout]
    a = (pattern16()[:, :, :n].astype(np.float32) / 65535.0 - 0.25) * 3.0  # negatives and > 1 kept
    img = read_image(cv2_write(tmp_path / "f.tiff", a[:, :, 0] if n == 1 else a))
    assert img.sample_format == "float32" and not img.is_integer
    np.testing.assert_array_equal(img.pixels, a[:, :, :1] if n == 1 else a[:, :, :3])
    if n == 4:
        np.testing.assert_array_equal(img.alpha, a[:, :, 3])


def test_planar_tiff_and_tiff_grey_alpha(tmp_path):
    """Layouts OpenCV does not write (tifffile writes them: the reader's own library, so this
    checks the layout handling, not the decoding)."""
    a = pattern16()
    tifffile.imwrite(tmp_path / "planar.tif", np.moveaxis(a[:, :, :3], -1, 0), photometric="rgb",
                     planarconfig="separate")
    img = read_image(tmp_path / "planar.tif")
    np.testing.assert_array_equal(np.round(img.pixels.astype(np.float64) * 65535), a[:, :, :3])
    tifffile.imwrite(tmp_path / "ga.tif", a[:, :, :2], photometric="minisblack", planarconfig="contig",
                     extrasamples=["unassalpha"])
    img = read_image(tmp_path / "ga.tif")
    assert img.pixels.shape == (H, W, 1) and img.alpha is not None
    np.testing.assert_array_equal(np.round(img.alpha.astype(np.float64) * 65535), a[:, :, 1])


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("layout", ["RGB", "RGBA", "Y", "YA"])
def test_exr_layouts_and_depths(dtype, layout, tmp_path):
    v = pattern16().astype(np.float64) / 65535.0
    chans = {c: v[:, :, i].astype(dtype) for i, c in enumerate(layout)}
    path = tmp_path / "t.exr"
    if layout == "RGB" and dtype == np.float32:
        write_exr(path, v[:, :, :3].astype(np.float32))  # glasspt's own writer
    else:
        write_raw_exr(path, chans)
    img = read_image(path)
    assert img.sample_format == np.dtype(dtype).name and img.file_format == "EXR"
    colour = [c for c in layout if c != "A"]
    want = np.stack([chans[c].astype(np.float32) for c in colour], axis=-1)
    np.testing.assert_array_equal(img.pixels, want)
    if dtype == np.float32:  # a float EXR holds the 16-bit pattern exactly
        np.testing.assert_allclose(img.pixels * 65535.0, pattern16()[:, :, :len(colour)], rtol=0, atol=0.5)
    if "A" in layout:
        np.testing.assert_array_equal(img.alpha, chans["A"].astype(np.float32))
    else:
        assert img.alpha is None


def test_srgb_curve_at_known_points_and_round_trip(tmp_path):
    pts = np.array([0.0, 0.04045, 0.5, 1.0])
    want = np.array([0.0, 0.04045 / 12.92, ((0.5 + 0.055) / 1.055) ** 2.4, 1.0])
    np.testing.assert_allclose(srgb_decode(pts), want, rtol=1e-12, atol=0)
    assert srgb_decode(0.04045 + 1e-9) == pytest.approx(0.04045 / 12.92, rel=1e-6)  # the pieces meet
    np.testing.assert_allclose(srgb_encode(want), pts, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(srgb_decode(-pts), -want)  # odd extension
    codes = np.arange(65536)
    back = np.round(srgb_encode(srgb_decode(codes / 65535.0)) * 65535.0)
    assert np.max(np.abs(back - codes)) <= 1
    c8 = np.arange(256)
    assert np.max(np.abs(linear_to_srgb8(srgb_decode(c8 / 255.0)).astype(int) - c8)) <= 1  # the 8-bit encoder
    # the 16-bit writer and the reader: within one code in encoded units
    lin = np.random.default_rng(3).random((H, W, 3))
    write_png16(tmp_path / "w.png", lin)
    img = read_image(tmp_path / "w.png")
    assert img.sample_format == "uint16" and img.alpha is None
    np.testing.assert_allclose(img.pixels, srgb_encode(lin), rtol=0, atol=1.0 / 65535)
    t = load_target(tmp_path / "w.png", W, H)
    assert t.encoding == "srgb"
    np.testing.assert_allclose(t.pixels, lin, rtol=0, atol=2e-4)
    assert load_target(tmp_path / "w.png", W, H, encoding="linear").pixels == pytest.approx(img.pixels)


def test_negative_exr_target_accepted_by_file_and_array_paths(tmp_path):
    from glasspt.inverse.stages import _target_of

    a = np.linspace(-0.5, 1.5, H * W * 3, dtype=np.float32).reshape(H, W, 3)
    write_exr(tmp_path / "neg.exr", a)
    by_file = load_target(tmp_path / "neg.exr", W, H)
    by_array = target_from_array(a, W, H)
    np.testing.assert_array_equal(by_file.pixels, a)
    np.testing.assert_array_equal(by_array.pixels, a)
    assert by_file.encoding == by_array.encoding == "linear" and not by_file.saturated.any()
    for t in (tmp_path / "neg.exr", a):  # what glasspt.fit and glasspt fit both go through
        np.testing.assert_array_equal(_target_of(t, W, H, FitConfig()).pixels, a)


def test_saturated_pixels_counted_and_left_out_of_the_fit(tmp_path):
    import glasspt
    from glasspt.inverse import stages

    codes = np.full((16, 16, 3), 30000, np.uint16)
    codes[2, 3:8, 1] = 65535  # 5 pixels clipped in one channel
    codes[9, 9] = 65535  # 1 clipped in all
    codes[5, 5, 0] = 65534  # one code short: not saturated
    cv2_write(tmp_path / "sat.png", codes)
    t = load_target(tmp_path / "sat.png", 16, 16)
    assert t.saturation == 1.0 and int(t.saturated.sum()) == 6 and not t.saturated[5, 5]
    assert not load_target(tmp_path / "sat.png", 16, 16, saturation="none").saturated.any()
    assert int(load_target(tmp_path / "sat.png", 16, 16, saturation=0.4).saturated.sum()) == 256
    write_exr(tmp_path / "sat.exr", codes / 65535.0)
    assert load_target(tmp_path / "sat.exr", 16, 16).saturation is None  # float: none by default
    assert int(load_target(tmp_path / "sat.exr", 16, 16, saturation=1.0).saturated.sum()) == 6

    scene = glasspt.load_scene(SCENE1)
    lines: list[str] = []
    mask = np.zeros((16, 16), np.float32)
    mask[:10] = 1.0  # rows 0-9: 160 pixels, all 6 saturated ones among them
    setup = stages.prepare(scene, [View(None, tmp_path / "sat.png", mask)], ["glass_red.Kt"], None, None,
                           FitConfig(), 16, 16, None, None, None, lines.append)
    assert setup.data.count == 154
    assert not np.isin(np.flatnonzero(t.saturated.reshape(-1)), setup.data.ids).any()
    assert "fitting 154 of 256 pixels" in lines[0] and "6 left out as saturated" in lines[0], lines
    only = np.zeros((16, 16), np.float32)
    only[9, 9] = 1.0
    with pytest.raises(ImageError, match=r"sat\.png: all 1 candidate pixels are saturated"):
        stages.prepare(scene, [View(None, tmp_path / "sat.png", only)], ["glass_red.Kt"], None, None, FitConfig(),
                       16, 16, None, None, None, None)


def test_gain_context_pixels_are_drawn_from_the_unsaturated_ones(tmp_path):
    """A view's context pixels (no pilot path reaches the material: they tie its gain) are drawn
    among its unsaturated pixels, so a lamp that fills that part of the film does not use up the
    draw; with at least MIN_CONTEXT of them the view's start gain comes from them alone."""
    import glasspt
    from glasspt.inverse import stages

    scene = glasspt.load_scene(SCENE1)
    n = 32

    def context_of(codes: np.ndarray, name: str) -> tuple[np.ndarray, stages.Setup, list[str]]:
        cv2_write(tmp_path / name, codes)
        lines: list[str] = []
        setup = stages.prepare(scene, [View(None, tmp_path / name)], ["glass_red.Kt"], None, None,
                               FitConfig(gain_context=n * n), n, n, None, None, None, lines.append, fit_gain=True)
        material = setup.renderer.touch_fraction([scene.materials.index("glass_red")], 32,
                                                 seed=stages.seed_of(0, stages.Stream.PILOT, 0)).reshape(-1) > 0
        return setup.data.ids[~material[setup.data.ids]], setup, lines

    codes = np.full((n, n, 3), 20000, np.uint16)
    untouched, _, _ = context_of(codes, "plain.png")
    assert untouched.size >= 2 * stages.MIN_CONTEXT
    lamp = untouched[: untouched.size - stages.MIN_CONTEXT]  # all but MIN_CONTEXT of them clipped
    codes.reshape(-1, 3)[lamp] = 65535
    context, setup, lines = context_of(codes, "lamp.png")
    np.testing.assert_array_equal(context, np.setdiff1d(untouched, lamp))
    assert f"and {stages.MIN_CONTEXT} it never reaches for the gain" in lines[0], lines
    assert setup.gains_from_context and "least squares on the pixels no fitted material reaches" in lines[1], lines


def test_mask_alpha_from_an_rgba_png_target(tmp_path):
    import glasspt
    from glasspt.inverse import stages

    rgba = np.zeros((16, 16, 4), np.uint16)
    rgba[..., :3] = 20000
    rgba[4:8, 4:12, 3] = 65535
    rgba[8, 4, 3] = 257  # a faint weight, kept at full depth
    cv2_write(tmp_path / "rgba.png", rgba)
    scene = glasspt.load_scene(SCENE1)
    setup = stages.prepare(scene, [View(None, tmp_path / "rgba.png", "alpha")], ["glass_red.Kt"], None, None,
                           FitConfig(), 16, 16, None, None, None, None)
    assert setup.data.count == 33
    np.testing.assert_array_equal(setup.data.ids, np.flatnonzero(rgba[..., 3].reshape(-1) > 0))
    row = int(np.flatnonzero(setup.data.ids == 8 * 16 + 4)[0])
    np.testing.assert_allclose(setup.data.w[row], np.sqrt(257 / 65535), rtol=1e-6)
    # a mask file's own alpha, and its first channel when its alpha is opaque everywhere
    np.testing.assert_allclose(load_mask(tmp_path / "rgba.png", 16, 16), rgba[..., 3] / 65535, rtol=0, atol=1e-7)
    grey = np.zeros((16, 16, 4), np.uint16)
    grey[..., 0] = 65535
    grey[..., 3] = 65535
    cv2_write(tmp_path / "opaque.png", grey)
    assert np.all(load_mask(tmp_path / "opaque.png", 16, 16) == 1.0)
    cv2_write(tmp_path / "rgb.png", rgba[..., :3])
    with pytest.raises(ImageError, match=r"rgb\.png: --mask alpha: the target has no alpha channel"):
        stages.prepare(scene, [View(None, tmp_path / "rgb.png", "alpha")], ["glass_red.Kt"], None, None, FitConfig(),
                       16, 16, None, None, None, None)


def test_bad_images_are_one_line_errors_naming_the_file(tmp_path):
    good = png_bytes(np.zeros((4, 4, 3), np.uint16), 2)
    (tmp_path / "trunc.png").write_bytes(good[:45])  # signature and a cut IHDR/IDAT
    bad_idat = bytearray(good)
    bad_idat[-20:-14] = b"\xff" * 6  # the IDAT's zlib data mangled
    (tmp_path / "mangled.png").write_bytes(bytes(bad_idat))
    (tmp_path / "fake.png").write_bytes(b"GIF89a not a png")
    (tmp_path / "fake.tif").write_bytes(b"not a tiff at all")
    (tmp_path / "a.jpg").write_bytes(b"\xff\xd8\xff")
    (tmp_path / "dir.png").mkdir()
    cv2_write(tmp_path / "nan.tif", np.array([[np.nan, 0.0]], np.float32))
    tifffile.imwrite(tmp_path / "five.tif", np.zeros((2, 2, 5), np.uint8), photometric="minisblack",
                     planarconfig="contig")  # OpenCV writes 1, 3 or 4 channels only
    write_raw_exr(tmp_path / "int.exr", {"Y": np.zeros((2, 2), np.uint32)})
    (tmp_path / "badifd.tif").write_bytes(b"II*\x00garbage!")  # a TIFF header pointing nowhere
    tifffile.imwrite(tmp_path / "white.tif", np.zeros((2, 2), np.uint8), photometric="miniswhite")
    tifffile.imwrite(tmp_path / "bits.tif", np.zeros((2, 2), bool))
    tifffile.imwrite(tmp_path / "pages.tif", np.zeros((3, 2, 2), np.uint8), photometric="minisblack")
    cases = {
        "missing.png": "file not found", "dir.png": "not a file", "a.jpg": "unsupported image format ('.jpg'; "
        "supported: .exr, .png, .tif, .tiff)", "trunc.png": "corrupt or unreadable PNG",
        "mangled.png": "corrupt or unreadable PNG", "fake.png": "not a PNG file", "fake.tif": "not a TIFF file",
        "nan.tif": "1 samples are NaN/Inf", "five.tif": "unsupported channel count 5",
        "int.exr": "unsupported EXR sample format in channel(s) Y", "badifd.tif": "corrupt or unreadable TIFF",
        "white.tif": "unsupported TIFF photometric interpretation MINISWHITE",
        "bits.tif": "unsupported TIFF bit depth 1", "pages.tif": "TIFF has 3 pages",
    }
    for name, words in cases.items():
        with pytest.raises(ImageError) as e:
            read_image(tmp_path / name)
        msg = str(e.value)
        assert msg.startswith(str(tmp_path / name) + ": ") and words in msg and "\n" not in msg, msg
    cv2_write(tmp_path / "small.png", np.ones((4, 4), np.uint8))
    with pytest.raises(ImageError, match=r"small\.png: mask is 4x4 but the fit renders 16x16"):
        load_mask(tmp_path / "small.png", 16, 16)
    with pytest.raises(ImageError, match=r"small\.png: target is 4x4 but the fit renders 8x8"):
        load_target(tmp_path / "small.png", 8, 8)
    cv2_write(tmp_path / "zero.tif", np.zeros((4, 4), np.uint16))
    with pytest.raises(ImageError, match="zero everywhere"):
        load_mask(tmp_path / "zero.tif", 4, 4)
    for bad in ("0", "-1", "nan", "bright"):
        with pytest.raises(UsageError, match="--saturation: expected a positive number or 'none'"):
            FitConfig(saturation=bad)
    with pytest.raises(UsageError, match="--target-encoding: expected one of auto, linear, srgb"):
        FitConfig(target_encoding="gamma")
    assert FitConfig(saturation="0.9").saturation == 0.9 and FitConfig(saturation="None").saturation == "none"


def test_cli_bad_photo_inputs_exit_2_on_one_line(tmp_path, capsys):
    cv2_write(tmp_path / "rgb.png", np.full((16, 16, 3), 1000, np.uint16))
    cv2_write(tmp_path / "small.png", np.ones((4, 4), np.uint8))
    good = png_bytes(np.zeros((16, 16, 3), np.uint16), 2)
    (tmp_path / "trunc.png").write_bytes(good[:50])
    (tmp_path / "t.jpg").write_bytes(b"\xff\xd8\xff")
    base = ["fit", str(SCENE1), "--width", "16", "--height", "16", "--fit", "glass_red.Kt",
            "--out", str(tmp_path / "out")]
    cases = [
        (["--target", str(tmp_path / "t.jpg")], "t.jpg: unsupported image format"),
        (["--target", str(tmp_path / "trunc.png")], "trunc.png: corrupt or unreadable PNG"),
        (["--target", str(tmp_path / "missing.tif")], "missing.tif: file not found"),
        (["--target", str(tmp_path / "rgb.png"), "--mask", str(tmp_path / "small.png")],
         "small.png: mask is 4x4 but the fit renders 16x16"),
        (["--target", str(tmp_path / "rgb.png"), "--mask", "alpha"],
         "rgb.png: --mask alpha: the target has no alpha channel"),
        (["--target", str(tmp_path / "rgb.png"), "--saturation", "-2"], "--saturation: expected a positive number"),
    ]
    for extra, words in cases:
        code = main(base + extra)
        err = capsys.readouterr().err.strip()
        assert code == 2 and err.count("\n") == 0 and err.startswith("glasspt: error:"), err
        assert words in err and "Traceback" not in err, err
    # the installed entry point's way (a fresh process): one line on stderr, no traceback
    proc = subprocess.run([sys.executable, "-m", "glasspt.cli", *base, "--target", str(tmp_path / "trunc.png")],
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parent.parent)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "trunc.png: corrupt or unreadable PNG" in proc.stderr
