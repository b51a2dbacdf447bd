"""Targets of caustic design (odak_blender/caustic_targets.py): built-in pictures, files of
every kind read to luminance (against an independent sRGB decoding and Rec. 709 weighting),
and bad targets refused with a message naming TARGET."""
import numpy as np
import pytest
from PIL import Image

from odak_blender.caustic_targets import BUILTIN, TargetError, load_target


def srgb_to_linear(v):
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_builtin_targets_load_without_a_download(name):
    target = load_target(name, 64)
    assert target.shape == (64, 64) and target.dtype == np.float64
    assert target.min() >= 0 and target.max() == 1.0


def test_a_colour_file_becomes_its_luminance(tmp_path):
    rgb = np.zeros((16, 16, 3), dtype=np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 100, 50
    rgb[4:8, 4:8] = 255
    Image.fromarray(rgb).save(tmp_path / "t.png")
    got = load_target(str(tmp_path / "t.png"), 16)
    y = 0.2126 * srgb_to_linear(200 / 255) + 0.7152 * srgb_to_linear(100 / 255) + 0.0722 * srgb_to_linear(50 / 255)
    assert got[0, 0] == pytest.approx(y / 1.0, rel=1e-12) and got[5, 5] == 1.0


def test_sixteen_bit_grey_and_transparency(tmp_path):
    grey = (np.arange(16 * 16).reshape(16, 16) * 200).astype(np.uint16)
    Image.fromarray(grey).save(tmp_path / "g.png")
    got = load_target(str(tmp_path / "g.png"), 16)
    expected = srgb_to_linear(grey / 65535.0)
    np.testing.assert_allclose(got, expected / expected.max(), rtol=1e-12)
    rgba = np.full((16, 16, 4), 255, dtype=np.uint8)
    rgba[:8, :, 3] = 0  # the top half transparent: no light there
    Image.fromarray(rgba).save(tmp_path / "a.png")
    got = load_target(str(tmp_path / "a.png"), 16)
    assert got[:8].max() == 0 and got[8:].min() == 1.0


def test_a_wide_picture_is_cropped_to_its_central_square(tmp_path):
    wide = np.zeros((20, 40), dtype=np.uint8)
    wide[:, 10:30] = 255  # exactly the central square is lit
    Image.fromarray(wide).save(tmp_path / "w.png")
    got = load_target(str(tmp_path / "w.png"), 20)
    assert got.shape == (20, 20) and got.min() == 1.0


def test_bad_targets_are_refused_clearly(tmp_path):
    (tmp_path / "notes.txt").write_text("not an image")
    Image.fromarray(np.zeros((1, 1), dtype=np.uint8)).save(tmp_path / "one.png")
    Image.fromarray(np.zeros((32, 32), dtype=np.uint8)).save(tmp_path / "black.png")
    cases = [(str(tmp_path / "missing.png"), r"TARGET: no such file .*missing\.png"),
             (str(tmp_path), r"TARGET: .* is a folder"),
             (str(tmp_path / "notes.txt"), r"TARGET: .*notes\.txt' is not an image Pillow can read"),
             (str(tmp_path / "one.png"), r"TARGET: 1x1 pixels; expected at least 8x8"),
             (str(tmp_path / "black.png"), r"TARGET: the picture is all black")]
    for spec, message in cases:
        with pytest.raises(TargetError, match=message):
            load_target(spec, 32)
    with pytest.raises(TargetError, match=r"--size: expected an integer >= 8, got 4"):
        load_target("ring", 4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["black.png", "notes.txt", "one.png"]  # nothing written
