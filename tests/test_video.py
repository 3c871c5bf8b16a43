"""FrameSource: video / folder / glob inputs, frame selection, colours, and its errors (no model involved)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from ttsa3r_jax.app.video import FrameSource, to_uint8
from ttsa3r_jax.images import normalize_uint8, preprocess_frame

EXAMPLES = Path(__file__).resolve().parent.parent / "ttsa3r_jax" / "examples"


def write_video(path: Path, n: int = 7, size=(192, 108), fps: float = 10.0) -> list[np.ndarray]:
    """An MJPG .avi whose frame k has a distinct colour pattern; returns the frames as decoded by OpenCV (RGB)."""
    w, h = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    yy, xx = np.mgrid[0:h, 0:w]
    for k in range(n):
        bgr = np.zeros((h, w, 3), np.uint8)
        bgr[..., 0] = (xx * 255 // w + 30 * k) % 256  # blue ramp shifted per frame
        bgr[..., 1] = (yy * 255 // h) % 256
        bgr[..., 2] = 20 + 30 * k  # red level encodes k
        writer.write(bgr)
    writer.release()
    cap = cv2.VideoCapture(str(path))
    decoded = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        decoded.append(bgr[..., ::-1].copy())
    cap.release()
    assert len(decoded) == n
    return decoded


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    return path, write_video(path)


def test_to_uint8_inverts_normalisation_exactly():
    values = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    np.testing.assert_array_equal(to_uint8(normalize_uint8(values)), values)


def test_video_frames_are_rgb_and_preprocessed_like_images(video):
    path, decoded = video
    src = FrameSource(path, size=64)
    assert src.kind == "video" and src.num_frames == 7 and src.source_fps == pytest.approx(10.0)
    frames = list(src.frames())
    assert [f.index for f in frames] == list(range(7))
    for f, rgb in zip(frames, decoded):
        np.testing.assert_array_equal(f.image, preprocess_frame(rgb, 64))
        np.testing.assert_array_equal(f.rgb, to_uint8(f.image))
    assert frames[0].image.shape == (32, 64, 3)
    # channel order: red encodes the frame index and grows with it, blue does not
    reds = [f.rgb[..., 0].mean() for f in frames]
    assert np.all(np.diff(reds) > 20)
    assert [f.timestamp for f in frames] == pytest.approx([k / 10.0 for k in range(7)])


@pytest.mark.parametrize(
    "interval,max_frames,expected",
    [
        (1, None, list(range(7))),
        (2, None, [0, 2, 4, 6]),
        (3, None, [0, 3, 6]),
        (2, 3, [0, 2, 4]),
        (1, 2, [0, 1]),
        (5, 10, [0, 5]),
    ],
)
def test_video_frame_selection(video, interval, max_frames, expected):
    path, decoded = video
    src = FrameSource(path, size=64, frame_interval=interval, max_frames=max_frames)
    assert src.num_frames == len(expected)
    frames = list(src.frames())
    assert [f.index for f in frames] == expected
    for f, k in zip(frames, expected):
        np.testing.assert_array_equal(f.image, preprocess_frame(decoded[k], 64))


def test_chunks_have_the_requested_size(video):
    path, _ = video
    chunks = list(FrameSource(path, size=64).chunks(3))
    assert [len(c) for c in chunks] == [3, 3, 1]
    assert chunks[0].images.shape == (3, 32, 64, 3) and chunks[0].images.dtype == np.float32
    assert chunks[0].rgb.dtype == np.uint8
    np.testing.assert_array_equal(np.concatenate([c.indices for c in chunks]), np.arange(7))


def test_image_folder_and_glob(tmp_path):
    folder = FrameSource(EXAMPLES, size=64, frame_interval=2, max_frames=2)
    assert folder.kind == "images" and folder.num_frames == 2
    frames = list(folder.frames())
    assert [Path(f.name).name for f in frames] == ["frame_0001.jpg", "frame_0003.jpg"]
    assert [f.index for f in frames] == [0, 2]
    np.testing.assert_array_equal(frames[1].image, preprocess_frame(EXAMPLES / "frame_0003.jpg", 64))
    globbed = FrameSource(str(EXAMPLES / "frame_000[45].jpg"), size=64)
    assert [Path(f.name).name for f in globbed.frames()] == ["frame_0004.jpg", "frame_0005.jpg"]
    single = FrameSource(EXAMPLES / "frame_0006.jpg", size=64)
    assert single.num_frames == 1 and len(list(single.frames())) == 1


def test_missing_input_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="input not found"):
        FrameSource(tmp_path / "nope.mp4")
    with pytest.raises(FileNotFoundError, match="no image files"):
        FrameSource(tmp_path)  # empty folder
    with pytest.raises(FileNotFoundError, match="no image files"):
        FrameSource(str(tmp_path / "*.png"))


def test_unreadable_video_raises_value_error(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    with pytest.raises(ValueError, match="cannot open video"):
        FrameSource(bad)


def test_frames_of_different_sizes_are_refused(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((90, 160, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((160, 90, 3), np.uint8))
    with pytest.raises(ValueError, match="all frames need one size"):
        list(FrameSource(tmp_path, size=64).frames())


@pytest.mark.parametrize("kwargs", [{"frame_interval": 0}, {"max_frames": 0}, {"frame_interval": 1.5}])
def test_bad_selection_values(kwargs):
    with pytest.raises(ValueError, match="must be an integer >= 1"):
        FrameSource(EXAMPLES, **kwargs)
