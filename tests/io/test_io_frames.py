import cv2
import numpy as np
import pytest

from torch_artseg.io import InputError, open_frames, open_masks
from torch_artseg.io.frames import list_image_files


def _write_rgb(path, rgb):
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _random_frames(n, h=24, w=32, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_folder_round_trip(tmp_path):
    frames = _random_frames(5)
    for i, f in enumerate(frames):
        _write_rgb(tmp_path / f"frame_{i:03d}.png", f)
    (tmp_path / "notes.txt").write_text("not a frame")
    src = open_frames(tmp_path)
    assert len(src) == 5
    assert src.image_size == (32, 24)
    assert src.kind == "folder"
    assert src.names == [f"frame_{i:03d}.png" for i in range(5)]
    got = list(src)
    assert [i for i, _ in got] == list(range(5))
    for (_, g), f in zip(got, frames):
        assert g.dtype == np.uint8 and g.shape == (24, 32, 3)
        np.testing.assert_array_equal(g, f)  # RGB order preserved, lossless
    # iterable twice, random access
    np.testing.assert_array_equal(src.read(3), frames[3])
    np.testing.assert_array_equal(src.read(-1), frames[4])
    assert len(list(src)) == 5


def test_sorted_by_name_natural_order(tmp_path):
    frames = _random_frames(4, seed=1)
    names = ["f10.png", "f2.png", "f1.jpg", "f9.bmp"]
    for name, f in zip(names, frames):
        _write_rgb(tmp_path / name, f)
    src = open_frames(tmp_path)
    assert src.names == ["f1.jpg", "f2.png", "f9.bmp", "f10.png"]
    got = dict(zip(src.names, (fr for _, fr in src)))
    np.testing.assert_array_equal(got["f2.png"], frames[1])
    np.testing.assert_array_equal(got["f9.bmp"], frames[3])  # BMP lossless
    assert np.abs(got["f1.jpg"].astype(int) - frames[2]).mean() < 80  # JPEG: lossy, same image size


def test_zero_padded_names_match_plain_sort(tmp_path):
    names = [f"{i:04d}.png" for i in (3, 0, 12, 7)]
    for n, f in zip(names, _random_frames(4)):
        _write_rgb(tmp_path / n, f)
    assert [p.name for p in list_image_files(tmp_path)] == sorted(names)


def test_gray_rgba_and_16bit_become_rgb(tmp_path):
    rng = np.random.default_rng(2)
    gray = rng.integers(0, 256, (10, 12), dtype=np.uint8)
    rgba = rng.integers(0, 256, (10, 12, 4), dtype=np.uint8)
    g16 = (gray.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "0.png"), gray)
    cv2.imwrite(str(tmp_path / "1.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    cv2.imwrite(str(tmp_path / "2.png"), g16)
    frames = [f for _, f in open_frames(tmp_path)]
    np.testing.assert_array_equal(frames[0], np.repeat(gray[:, :, None], 3, axis=2))
    np.testing.assert_array_equal(frames[1], rgba[:, :, :3])
    np.testing.assert_array_equal(frames[2], np.repeat(gray[:, :, None], 3, axis=2))
    assert all(f.shape == (10, 12, 3) and f.dtype == np.uint8 for f in frames)


def test_video_round_trip(tmp_path):
    path = tmp_path / "clip.avi"
    w, h, n = 64, 48, 7
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    if not writer.isOpened():
        pytest.skip("MJPG video writer not available in this OpenCV build")
    yy, xx = np.mgrid[0:h, 0:w]
    frames = []
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[..., 0] = (xx * 4 + 20 * i) % 256
        f[..., 1] = yy * 5
        f[..., 2] = 128
        frames.append(f)
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    src = open_frames(path)
    assert src.kind == "video"
    assert len(src) == n
    assert src.image_size == (w, h)
    assert src.names[0] == "clip.avi#0" and len(src.names) == n
    got = list(src)
    assert [i for i, _ in got] == list(range(n))
    for (_, g), f in zip(got, frames):
        assert g.shape == (h, w, 3) and g.dtype == np.uint8
        # lossy codec: close to the original, and channels not swapped
        assert np.abs(g.astype(int) - f).mean() < 6
    assert np.abs(src.read(2).astype(int) - frames[2]).mean() < 6


# ----------------------------------------------------------------------------- errors


def test_missing_path(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        open_frames(tmp_path / "nope")


def test_input_error_is_value_error():
    assert issubclass(InputError, ValueError)


def test_empty_folder_and_no_images(tmp_path):
    with pytest.raises(InputError, match="no image files"):
        open_frames(tmp_path)
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(InputError, match=r"no image files.*\.png"):
        open_frames(tmp_path)


def test_corrupt_frame_raises_when_reached(tmp_path):
    frames = _random_frames(4)
    for i, f in enumerate(frames):
        _write_rgb(tmp_path / f"{i:04d}.png", f)
    (tmp_path / "0002.png").write_bytes(b"this is not a png")
    src = open_frames(tmp_path)
    assert len(src) == 4
    seen = []
    with pytest.raises(InputError, match="0002.png"):
        for i, f in src:
            seen.append(i)
    assert seen == [0, 1]


def test_corrupt_first_frame(tmp_path):
    (tmp_path / "0000.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="0000.png"):
        open_frames(tmp_path)


def test_mixed_sizes(tmp_path):
    _write_rgb(tmp_path / "0000.png", _random_frames(1, 24, 32)[0])
    _write_rgb(tmp_path / "0001.png", _random_frames(1, 24, 32)[0])
    _write_rgb(tmp_path / "0002.png", _random_frames(1, 20, 30)[0])
    src = open_frames(tmp_path)
    with pytest.raises(InputError, match=r"0002\.png.*30x20.*32x24"):
        list(src)


def test_not_a_video(tmp_path):
    p = tmp_path / "movie.avi"
    p.write_text("definitely not a video file\n" * 10)
    with pytest.raises(InputError, match="movie.avi"):
        open_frames(p)
    q = tmp_path / "data.csv"
    q.write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="data.csv"):
        open_frames(q)


def test_single_image_is_not_a_sequence(tmp_path):
    p = tmp_path / "one.png"
    _write_rgb(p, _random_frames(1)[0])
    with pytest.raises(InputError, match="single image"):
        open_frames(p)


# ----------------------------------------------------------------------------- masks


def _write_masks(folder, masks):
    folder.mkdir()
    for i, m in enumerate(masks):
        assert cv2.imwrite(str(folder / f"{i:04d}.png"), m.astype(np.uint8) * 255)


def test_masks_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    masks = [rng.random((24, 32)) > 0.5 for _ in range(3)]
    _write_masks(tmp_path / "m", masks)
    # a label-style mask with value 1 and a colour mask count as object too
    cv2.imwrite(str(tmp_path / "m" / "0003.png"), masks[0].astype(np.uint8))
    col = np.zeros((24, 32, 3), np.uint8)
    col[..., 2] = masks[1] * 200
    cv2.imwrite(str(tmp_path / "m" / "0004.png"), col)
    src = open_masks(tmp_path / "m", expected_count=5, image_size=(32, 24))
    got = [m for _, m in src]
    assert len(src) == 5 and src.image_size == (32, 24)
    for g, want in zip(got, masks + [masks[0], masks[1]]):
        assert g.dtype == bool and g.shape == (24, 32)
        np.testing.assert_array_equal(g, want)


def test_masks_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        open_masks(tmp_path / "none", expected_count=1, image_size=(4, 4))
    masks = [np.ones((24, 32), bool)] * 3
    _write_masks(tmp_path / "m", masks)
    with pytest.raises(InputError, match=r"3 masks.*4 frames"):
        open_masks(tmp_path / "m", expected_count=4, image_size=(32, 24))
    with pytest.raises(InputError, match=r"32x24.*40x30"):
        open_masks(tmp_path / "m", expected_count=3, image_size=(40, 30))
    cv2.imwrite(str(tmp_path / "m" / "0002.png"), np.ones((10, 10), np.uint8))
    src = open_masks(tmp_path / "m", expected_count=3, image_size=(32, 24))
    with pytest.raises(InputError, match="0002.png"):
        list(src)
    (tmp_path / "e").mkdir()
    with pytest.raises(InputError, match="no image files"):
        open_masks(tmp_path / "e")
