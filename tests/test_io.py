"""EXR and PNG files: round trips, channel layouts, corrupt files, atomic writes."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import OpenEXR
import pytest

import glasspt.io.exr as exr_module
from glasspt.errors import ImageError
from glasspt.io import (
    linear_to_srgb8,
    read_exr,
    read_exr_channels,
    read_exr_rgb,
    write_exr,
    write_figure_png,
    write_png,
)


def image(h: int = 5, w: int = 7, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = (rng.random((h, w, 3)) * 10).astype(np.float32)
    a[0, 0] = [0.0, 1e-40, 3e38]  # zero, a denormal, a huge value
    a[0, 1] = [-1.5, 65504.0, 1 / 3]
    return a


def write_raw(path: Path, channels: dict[str, np.ndarray]) -> Path:
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(str(path))
    return path


def one_line_error(fn, *args) -> ImageError:
    with pytest.raises(ImageError) as info:
        fn(*args)
    assert "\n" not in str(info.value)
    return info.value


# --------------------------------------------------------------------------------------------
# EXR


def test_exr_roundtrip_is_bit_exact(tmp_path):
    a = image()
    p = tmp_path / "a.exr"
    write_exr(p, a)
    b = read_exr_rgb(p)
    assert b.dtype == np.float32 and b.shape == a.shape
    assert a.tobytes() == b.tobytes()
    c = read_exr(p)
    assert c.shape == (5, 7, 3) and c.tobytes() == a.tobytes()
    assert sorted(read_exr_channels(p)) == ["B", "G", "R"]


def test_exr_accepts_float64_and_writes_float32_channels(tmp_path):
    a = image().astype(np.float64)
    p = tmp_path / "a.exr"
    write_exr(p, a)
    f = OpenEXR.File(str(p), separate_channels=True)
    assert {k: v.pixels.dtype for k, v in f.channels().items()} == {c: np.float32 for c in "RGB"}
    np.testing.assert_array_equal(read_exr_rgb(p), a.astype(np.float32))


def test_exr_extra_header(tmp_path):
    p = tmp_path / "a.exr"
    write_exr(p, image(), {"glasspt_spp": 64, "glasspt_scene": "scenes/room.toml", "glasspt_ior": 1.5,
                           "flag": np.int64(3)})
    h = OpenEXR.File(str(p), header_only=True).header()
    assert h["glasspt_spp"] == 64 and h["glasspt_scene"] == "scenes/room.toml"
    assert h["glasspt_ior"] == pytest.approx(1.5) and h["flag"] == 3
    assert "reserved" in one_line_error(write_exr, p, image(), {"channels": "x"}).message
    assert "str, int or float" in one_line_error(write_exr, p, image(), {"bad": {"a": 1}}).message


def test_exr_rgba_and_y(tmp_path):
    rgba = np.random.default_rng(1).random((4, 6, 4)).astype(np.float32)
    p = write_raw(tmp_path / "rgba.exr", {"RGBA": rgba})
    np.testing.assert_array_equal(read_exr_rgb(p), rgba[..., :3])
    np.testing.assert_array_equal(read_exr(p), rgba)

    y = np.random.default_rng(2).random((4, 6)).astype(np.float32)
    p = write_raw(tmp_path / "y.exr", {"Y": y})
    out = read_exr_rgb(p)
    assert out.shape == (4, 6, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], y)
    assert read_exr(p).shape == (4, 6, 1)

    half = write_raw(tmp_path / "half.exr", {"RGB": rgba[..., :3].astype(np.float16)})
    out = read_exr_rgb(half)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, rgba[..., :3].astype(np.float16).astype(np.float32))


def test_exr_missing_channels(tmp_path):
    z = np.zeros((3, 3), np.float32)
    p = write_raw(tmp_path / "z.exr", {"Z": z})
    e = one_line_error(read_exr_rgb, p)
    assert e.file == str(p) and "no R, G, B or Y channels" in e.message and "Z" in e.message
    p = write_raw(tmp_path / "rg.exr", {"R": z, "G": z})
    e = one_line_error(read_exr_rgb, p)
    assert "missing channel(s) B" in e.message and "found: G, R" in e.message


def test_exr_nan_inf_rejected_on_read_and_write(tmp_path):
    a = image()
    a[2, 3, 1] = np.nan
    p = write_raw(tmp_path / "nan.exr", {"RGB": a})
    e = one_line_error(read_exr_rgb, p)
    assert "NaN/Inf" in e.message and "'G'" in e.message
    a[2, 3, 1] = np.inf
    p = write_raw(tmp_path / "inf.exr", {"RGB": a})
    assert "NaN/Inf" in one_line_error(read_exr, p).message
    assert "NaN/Inf" in one_line_error(write_exr, tmp_path / "w.exr", a).message
    assert not (tmp_path / "w.exr").exists()


def test_exr_bad_files(tmp_path):
    e = one_line_error(read_exr_rgb, tmp_path / "missing.exr")
    assert e.file == str(tmp_path / "missing.exr") and "not found" in e.message

    text = tmp_path / "text.exr"
    text.write_text("hello, not an image")
    assert "not an OpenEXR file" in one_line_error(read_exr_rgb, text).message

    png = tmp_path / "image.exr"
    write_png(png, image())
    assert "not an OpenEXR file" in one_line_error(read_exr, png).message

    good = tmp_path / "good.exr"
    write_exr(good, image(32, 32))
    data = good.read_bytes()
    for n, cut in enumerate([8, len(data) // 2, len(data) - 16]):
        bad = tmp_path / f"trunc{n}.exr"
        bad.write_bytes(data[:cut])
        assert "corrupt or unreadable EXR" in one_line_error(read_exr_rgb, bad).message
    garbled = tmp_path / "garbled.exr"
    garbled.write_bytes(data[:4] + bytes(range(256)) * 4)
    assert "corrupt or unreadable EXR" in one_line_error(read_exr_rgb, garbled).message

    assert "not a file" in one_line_error(read_exr, tmp_path).message


def test_exr_write_bad_input(tmp_path):
    p = tmp_path / "a.exr"
    assert "(H, W, 3)" in one_line_error(write_exr, p, np.zeros((4, 4), np.float32)).message
    assert "(H, W, 3)" in one_line_error(write_exr, p, np.zeros((4, 4, 4), np.float32)).message
    assert "(H, W, 3)" in one_line_error(write_exr, p, np.zeros((0, 4, 3), np.float32)).message
    assert "does not exist" in one_line_error(write_exr, tmp_path / "no" / "a.exr", image()).message
    assert not p.exists()


def test_exr_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "render.exr"
    old = image(seed=3)
    write_exr(p, old)
    before = p.read_bytes()

    class BrokenFile:
        def __init__(self, header, channels):
            pass

        def write(self, path):
            Path(path).write_bytes(b"half-written junk")
            raise RuntimeError("disk full\nsecond line")

    class FakeOpenEXR:
        ZIP_COMPRESSION = OpenEXR.ZIP_COMPRESSION
        scanlineimage = OpenEXR.scanlineimage
        File = BrokenFile

    monkeypatch.setattr(exr_module, "OpenEXR", FakeOpenEXR)
    e = one_line_error(write_exr, p, image(seed=4))
    assert "disk full second line" in e.message
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["render.exr"]  # no temp file left
    np.testing.assert_array_equal(read_exr_rgb(p), old)

    write_exr(p, image(seed=5))  # a successful write replaces it
    np.testing.assert_array_equal(read_exr_rgb(p), image(seed=5))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["render.exr"]


# --------------------------------------------------------------------------------------------
# PNG


def png_chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    out, i = [], 8
    while i < len(data):
        (n,) = struct.unpack(">I", data[i : i + 4])
        kind, body = data[i + 4 : i + 8], data[i + 8 : i + 8 + n]
        (crc,) = struct.unpack(">I", data[i + 8 + n : i + 12 + n])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF
        out.append((kind, body))
        i += 12 + n
    return out


def test_png_decodes(tmp_path):
    a = image(6, 9) / 10
    p = tmp_path / "a.png"
    write_png(p, a)
    chunks = png_chunks(p.read_bytes())
    assert [k for k, _ in chunks] == [b"IHDR", b"IDAT", b"IEND"]
    w, h, depth, ctype = struct.unpack(">IIBB", chunks[0][1][:10])
    assert (w, h, depth, ctype) == (9, 6, 8, 2)
    raw = np.frombuffer(zlib.decompress(chunks[1][1]), np.uint8).reshape(6, 1 + 9 * 3)
    assert np.all(raw[:, 0] == 0)
    np.testing.assert_array_equal(raw[:, 1:].reshape(6, 9, 3), linear_to_srgb8(a))
    im = mpimg.imread(str(p))
    assert im.shape == (6, 9, 3)
    np.testing.assert_array_equal(np.round(im * 255).astype(np.uint8), linear_to_srgb8(a))


def test_srgb_tonemap_values():
    x = np.array([[[0.0, 0.5, 1.0], [2.0, -1.0, np.nan], [0.002, 0.25, np.inf]]], np.float32)
    y = linear_to_srgb8(x)
    assert y.dtype == np.uint8
    np.testing.assert_array_equal(y[0, 0], [0, 188, 255])
    np.testing.assert_array_equal(y[0, 1], [255, 0, 0])
    np.testing.assert_array_equal(y[0, 2], [round(0.002 * 12.92 * 255), 137, 255])
    np.testing.assert_array_equal(linear_to_srgb8(x[..., 1:2] * 0.5, exposure=1.0), linear_to_srgb8(x[..., 1:2]))


def test_png_errors_and_atomicity(tmp_path):
    p = tmp_path / "a.png"
    write_png(p, np.zeros((2, 2, 3)))
    before = p.read_bytes()
    assert "(H, W, 3)" in one_line_error(write_png, p, np.zeros((2, 2))).message
    assert "exposure" in one_line_error(write_png, p, np.zeros((2, 2, 3)), float("nan")).message
    assert "does not exist" in one_line_error(write_png, tmp_path / "x" / "a.png", np.zeros((2, 2, 3))).message
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.png"]


def test_figure_png_is_written_atomically(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [1, 0])
    p = tmp_path / "fig.png"
    write_figure_png(p, fig, dpi=50)
    assert mpimg.imread(str(p)).shape[:2] == (50, 100)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["fig.png"]  # no temporary file left
    err = one_line_error(write_figure_png, tmp_path / "no" / "fig.png", fig)
    assert err.file == str(tmp_path / "no" / "fig.png") and "cannot write PNG" in err.message
    plt.close(fig)


def test_written_files_get_the_ordinary_mode_not_the_temporary_files(tmp_path):
    """The atomic writes go through a mkstemp file (mode 0600); the file put in place must have
    the mode an ordinary open() would give it: 0666 less the umask (0644 under umask 022)."""
    import os
    import stat

    old = os.umask(0o022)
    try:
        write_exr(tmp_path / "a.exr", image(seed=5))
        write_png(tmp_path / "a.png", image(seed=5))
    finally:
        os.umask(old)
    for name in ("a.exr", "a.png"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name


def _record_fsyncs(monkeypatch, target: Path) -> list[tuple[str, bool]]:
    """Patch os.fsync to log, per call, what the descriptor is ("dir" for ``target``'s folder,
    "file" for a regular file) and whether the new file had been renamed to ``target`` by then
    (``target`` exists beforehand, so: whether its inode is no longer the old file's)."""
    import os
    import stat

    old = os.stat(target)
    calls: list[tuple[str, bool]] = []
    real = os.fsync

    def fsync(fd):
        st = os.fstat(fd)
        renamed = not os.path.samestat(os.stat(target), old)
        if stat.S_ISDIR(st.st_mode):
            assert os.path.samestat(st, os.stat(target.parent))
            calls.append(("dir", renamed))
        else:
            assert not os.path.samestat(st, old)
            calls.append(("file", renamed))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return calls


@pytest.mark.parametrize("writer", ["atomic_path", "exr", "png", "checkpoint"])
def test_atomic_writes_fsync_the_file_before_the_rename_and_the_folder_after(tmp_path, monkeypatch, writer):
    """A power cut after the rename must not leave an empty file: the data reaches the disk
    (fsync of the temporary file) before the rename, and the rename itself (fsync of the folder)
    right after it."""
    from glasspt.integrator.accumulator import Accumulator
    from glasspt.io.atomic import atomic_path

    target = tmp_path / {"atomic_path": "a.json", "exr": "a.exr", "png": "a.png", "checkpoint": "a.ckpt.npz"}[writer]
    target.write_bytes(b"the last good file")  # replacing an existing file, as a checkpoint does
    calls = _record_fsyncs(monkeypatch, target)
    if writer == "atomic_path":
        with atomic_path(target) as tmp, open(tmp, "w") as f:
            f.write("{}")
    elif writer == "exr":
        write_exr(target, image())
    elif writer == "png":
        write_png(target, image())
    else:
        Accumulator.empty(4, 1, 0, "fingerprint").save(target)
    assert calls == [("file", False), ("dir", True)]
    assert target.read_bytes() != b"the last good file"
