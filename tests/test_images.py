"""Image preprocessing: bit-exact parity with the official loader goldens, input forms, EXIF, resize branches,
errors."""

from pathlib import Path

import numpy as np
import PIL.Image
import pytest

from ttsa3r_jax.images import load_images, preprocess_frame, resize_and_crop

HERE = Path(__file__).resolve().parent
FIXTURES = HERE / "fixtures"
EXAMPLES = HERE.parent / "ttsa3r_jax" / "examples"
FRAMES = [str(EXAMPLES / f"frame_{i:04d}.jpg") for i in range(1, 7)]


def _golden(name):
    return np.load(FIXTURES / name)["img"].transpose(0, 2, 3, 1)  # (T,3,H,W) -> (T,H,W,3)


@pytest.mark.parametrize(
    "fixture, size, n",
    [
        ("preproc512_golden.npz", 512, 3),
        ("preproc224_golden.npz", 224, 3),
        ("tiny_dpt_inputs.npz", 96, 6),
        ("tiny_linear_inputs.npz", 224, 4),
    ],
)
def test_load_images_bit_exact(fixture, size, n):
    want = _golden(fixture)
    got = load_images(FRAMES[:n], size=size)
    assert got.dtype == np.float32 and got.shape == want.shape
    assert float(np.abs(got - want).max()) == 0.0


def _rgb_u8(w, h, seed=0):
    rng = np.random.default_rng(seed)
    # smooth-ish content so resampling filters give distinguishable results
    base = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return np.asarray(PIL.Image.fromarray(base).resize((w, h), PIL.Image.BILINEAR))


def test_input_forms_agree(tmp_path):
    ref = load_images(FRAMES[:2], size=96)
    arrays = [np.asarray(PIL.Image.open(p).convert("RGB")) for p in FRAMES[:2]]
    assert np.array_equal(load_images(arrays, size=96), ref)
    assert np.array_equal(load_images(np.stack(arrays), size=96), ref)
    assert np.array_equal(load_images([PIL.Image.open(p) for p in FRAMES[:2]], size=96), ref)
    assert np.array_equal(load_images([Path(p) for p in FRAMES[:2]], size=96), ref)
    assert np.array_equal(preprocess_frame(arrays[1], 96), ref[1])
    assert np.array_equal(load_images(FRAMES[0], size=96), ref[:1])
    # directory and glob: sorted image files only
    for _i, p in enumerate(FRAMES[:2][::-1]):
        (tmp_path / Path(p).name).write_bytes(Path(p).read_bytes())
    (tmp_path / "notes.txt").write_text("not an image")
    assert np.array_equal(load_images(str(tmp_path), size=96), ref)
    assert np.array_equal(load_images(str(tmp_path / "frame_*.jpg"), size=96), ref)


def test_bgr_array_is_not_rgb():
    rgb = np.asarray(PIL.Image.open(FRAMES[0]).convert("RGB"))
    assert not np.array_equal(preprocess_frame(rgb[..., ::-1], 96), preprocess_frame(rgb, 96))


def test_exif_orientation_applied(tmp_path):
    arr = _rgb_u8(80, 40)
    exif = PIL.Image.Exif()
    exif[0x0112] = 6  # rotate 90 deg clockwise for display
    path = tmp_path / "rot.png"
    PIL.Image.fromarray(arr).save(path, exif=exif)
    upright = np.asarray(PIL.Image.fromarray(arr).transpose(PIL.Image.Transpose.ROTATE_270))
    got = load_images([str(path)], size=64)[0]
    assert got.shape == (64, 32, 3)  # portrait after orientation: 40x80 -> 32x64
    assert np.array_equal(got, preprocess_frame(upright, 64))


def test_enlarge_uses_bicubic_and_shrink_lanczos():
    arr = _rgb_u8(40, 30)  # long side 40 < 96: enlarged
    got = preprocess_frame(arr, 96)
    assert got.shape == (64, 96, 3)  # 96x72 -> crop to 96x64
    img = PIL.Image.fromarray(arr)
    for method, same in ((PIL.Image.BICUBIC, True), (PIL.Image.LANCZOS, False)):
        manual = np.asarray(img.resize((96, 72), method).crop((0, 4, 96, 68)))
        manual = (manual.astype(np.float32) / np.float32(255) - np.float32(0.5)) / np.float32(0.5)
        assert np.array_equal(got, manual) is same
    big = _rgb_u8(400, 300)
    manual = np.asarray(PIL.Image.fromarray(big).resize((96, 72), PIL.Image.LANCZOS).crop((0, 4, 96, 68)))
    manual = (manual.astype(np.float32) / np.float32(255) - np.float32(0.5)) / np.float32(0.5)
    assert np.array_equal(preprocess_frame(big, 96), manual)


def test_crop_shapes_per_branch():
    # size 224 on a portrait image: short side -> 224, centred square
    assert preprocess_frame(_rgb_u8(300, 500), 224).shape == (224, 224, 3)
    # square image, non-224 branch: height is 3/4 of the width unless square_ok
    sq = PIL.Image.fromarray(_rgb_u8(100, 100))
    assert resize_and_crop(sq, 64).size == (64, 48)
    assert resize_and_crop(sq, 64, square_ok=True).size == (64, 64)
    # odd sizes are cropped to multiples of 16
    assert preprocess_frame(_rgb_u8(1000, 370), 500).shape == (176, 496, 3)
    out = preprocess_frame(_rgb_u8(50, 50), 512)
    assert out.min() >= -1.0 and out.max() <= 1.0


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="empty"):
        load_images([], size=512)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_images([str(tmp_path / "missing.jpg")], size=512)
    with pytest.raises(FileNotFoundError):
        load_images(str(tmp_path / "nothing_here_*.jpg"), size=512)
    with pytest.raises(FileNotFoundError, match="no image files"):
        load_images(str(tmp_path), size=512)  # empty directory
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"definitely not a jpeg")
    with pytest.raises(ValueError, match="cannot read image"):
        load_images([str(bad)], size=512)
    for size in (0, -16, 1.5, "512", True, None):
        with pytest.raises(ValueError, match="size must be a positive int"):
            load_images(FRAMES[:1], size=size)
    with pytest.raises(ValueError, match=r"frame 1 .*all frames need one size"):
        load_images([_rgb_u8(160, 90), _rgb_u8(90, 160)], size=64)
    with pytest.raises(ValueError, match="uint8"):
        load_images([np.zeros((32, 32, 3), np.float32)], size=64)
    with pytest.raises(ValueError, match="too small"):
        preprocess_frame(_rgb_u8(40, 4), 16)
    assert preprocess_frame(_rgb_u8(64, 48), np.int64(32)).shape == (16, 32, 3)
