"""Reading input sequences: a folder of frames or a video file, and silhouette masks.

Frames come back as ``uint8`` arrays of shape ``(H, W, 3)`` in **RGB** order (OpenCV's
BGR is converted), whatever the file holds: grayscale frames are replicated to three
channels, an alpha channel is dropped, 16-bit frames are scaled to 8 bits and
floating-point TIFFs are read as values in ``[0, 1]``.

Everything a user can get wrong about the input raises :class:`InputError` (a
``ValueError``) whose message names the file and what was expected and found, so that a
command-line front end can print it and exit without a traceback. Problems in a single
frame (undecodable file, wrong size) are raised when that frame is reached, so the
outputs of the frames before it are kept.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

__all__ = [
    "InputError",
    "IMAGE_EXTENSIONS",
    "FrameSource",
    "MaskSource",
    "open_frames",
    "open_masks",
    "list_image_files",
]

#: File name extensions (lower case) recognised as still images.
IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class InputError(ValueError):
    """A problem with the user's input data (missing file, corrupt frame, bad sizes).

    The message is meant to be shown to the user as is.
    """


# ----------------------------------------------------------------------------- helpers


def _natural_key(name: str) -> tuple:
    """Sort key: runs of digits compare as numbers (``f2`` < ``f10``), the rest as text.

    For zero-padded names this is the same order as plain lexicographic sorting.
    """
    parts = re.split(r"(\d+)", name)
    return tuple((0, int(p), p) if p.isdigit() else (1, p.lower(), p) for p in parts if p != "")


def list_image_files(folder: str | os.PathLike) -> list[Path]:
    """Image files directly inside ``folder`` (extensions :data:`IMAGE_EXTENSIONS`, any
    case), sorted by name in natural order (digit runs compared numerically; for
    zero-padded names this is plain sorted order). Hidden files are skipped."""
    folder = Path(folder)
    files = [
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS
    ]
    files.sort(key=lambda p: _natural_key(p.name))
    return files


def _to_rgb_uint8(img: np.ndarray, name: str) -> np.ndarray:
    """Convert an image decoded by OpenCV (BGR/BGRA/gray, 8 or 16 bit) to RGB uint8."""
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype == np.float32 or img.dtype == np.float64:
        img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"{name}: unsupported pixel type {img.dtype}; expected 8- or 16-bit images")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise InputError(f"{name}: unsupported image layout {img.shape}; expected gray, RGB or RGBA")


def _decode_file(path: Path, flags: int) -> np.ndarray:
    """Decode an image file (works with non-ASCII paths); raise InputError if it fails."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"cannot read frame file '{path}': {exc.strerror or exc}") from None
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise InputError(
            f"cannot decode '{path}' as an image (corrupt or unsupported file; expected "
            f"one of {', '.join(IMAGE_EXTENSIONS)})"
        )
    return img


def _read_rgb(path: Path) -> np.ndarray:
    return _to_rgb_uint8(_decode_file(path, cv2.IMREAD_UNCHANGED), f"'{path}'")


def _check_size(img: np.ndarray, expected: tuple[int, int], what: str) -> None:
    w, h = img.shape[1], img.shape[0]
    if (w, h) != tuple(expected):
        raise InputError(
            f"{what} has size {w}x{h} (WxH) but the sequence's frames are "
            f"{expected[0]}x{expected[1]}; all frames must have the same size"
        )


# ----------------------------------------------------------------------------- frames


class FrameSource:
    """A sequence of RGB frames from a folder of images or a video file.

    Use :func:`open_frames` to create one. Iterating yields ``(index, frame)`` with
    ``index`` counting from 0 and ``frame`` a ``uint8`` array ``(H, W, 3)`` in RGB order;
    it can be iterated several times (a video is reopened each time).

    Attributes:
        path: the folder or video file.
        kind: ``"folder"`` or ``"video"``.
        image_size: ``(W, H)`` in pixels.
        names: one display name per frame: the file name for folders,
            ``"<video name>#<index>"`` for videos.
        fps: frames per second reported by the video container (``None`` for folders or
            when unknown).
    """

    def __init__(
        self,
        path: Path,
        kind: str,
        image_size: tuple[int, int],
        files: Sequence[Path] = (),
        count: int = 0,
        fps: float | None = None,
        first: np.ndarray | None = None,
    ) -> None:
        self.path = path
        self.kind = kind
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.fps = fps
        self._files = list(files)
        self._count = len(self._files) if kind == "folder" else int(count)
        self._first = first

    def __len__(self) -> int:
        return self._count

    @property
    def names(self) -> list[str]:
        if self.kind == "folder":
            return [p.name for p in self._files]
        return [f"{self.path.name}#{i}" for i in range(self._count)]

    def __repr__(self) -> str:
        w, h = self.image_size
        return f"FrameSource({str(self.path)!r}, kind={self.kind!r}, frames={len(self)}, size={w}x{h})"

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        if self.kind == "folder":
            return self._iter_folder()
        return self._iter_video()

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based, negative counts from the end) as RGB ``uint8 (H, W, 3)``.

        For videos this seeks, which can be slow or imprecise with some codecs; prefer
        iterating.
        """
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        index %= n
        if self.kind == "folder":
            return self._load_file(index)
        cap = self._open_capture()
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            ok, bgr = cap.read()
            if not ok or bgr is None:
                raise InputError(f"cannot decode frame {index} of video '{self.path}'")
            frame = _to_rgb_uint8(bgr, f"frame {index} of video '{self.path}'")
            _check_size(frame, self.image_size, f"frame {index} of video '{self.path}'")
            return frame
        finally:
            cap.release()

    # -- folder
    def _load_file(self, i: int) -> np.ndarray:
        if i == 0 and self._first is not None:
            return self._first.copy()
        path = self._files[i]
        frame = _read_rgb(path)
        _check_size(frame, self.image_size, f"frame '{path}'")
        return frame

    def _iter_folder(self) -> Iterator[tuple[int, np.ndarray]]:
        for i in range(len(self._files)):
            yield i, self._load_file(i)

    # -- video
    def _open_capture(self) -> "cv2.VideoCapture":
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"cannot open video '{self.path}'")
        return cap

    def _iter_video(self) -> Iterator[tuple[int, np.ndarray]]:
        cap = self._open_capture()
        try:
            for i in range(self._count):
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    raise InputError(
                        f"cannot decode frame {i} of video '{self.path}' (the video reports "
                        f"{self._count} frames; the file may be truncated or corrupt)"
                    )
                what = f"frame {i} of video '{self.path}'"
                frame = _to_rgb_uint8(bgr, what)
                _check_size(frame, self.image_size, what)
                yield i, frame
        finally:
            cap.release()


def _count_video_frames(cap: "cv2.VideoCapture", path: Path) -> int:
    """Number of frames of an opened capture positioned at frame 0.

    The container's frame count is used when it can be verified cheaply (the last
    reported frame can be grabbed and the one after it cannot); otherwise the video is
    read through. The capture is consumed.
    """
    reported = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0))
    if reported > 0:
        try:
            if cap.set(cv2.CAP_PROP_POS_FRAMES, reported - 1) and cap.grab() and not cap.grab():
                return reported
        except cv2.error:
            pass
    # Unreliable or missing count: read through from the start.
    cap.release()
    cap2 = cv2.VideoCapture(str(path))
    n = 0
    try:
        while cap2.grab():
            n += 1
    finally:
        cap2.release()
    return n


def open_frames(path: str | os.PathLike) -> FrameSource:
    """Open a folder of frames or a video file.

    Args:
        path: a folder holding image files (:data:`IMAGE_EXTENSIONS`, sorted by name in
            natural order; other files are ignored) or a video file readable by OpenCV.

    Returns:
        A :class:`FrameSource`; its first frame has been decoded to learn
        ``image_size`` ``(W, H)``.

    Raises:
        InputError: the path does not exist; the folder holds no image files; the first
            frame cannot be decoded; the file is not a video OpenCV can open or it yields
            no frames. Later frames that are corrupt or of another size raise when
            reached during iteration.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"input '{p}' does not exist; expected a folder of frames or a video file")
    if p.is_dir():
        files = list_image_files(p)
        if not files:
            raise InputError(
                f"folder '{p}' holds no image files; expected frames with extensions "
                f"{', '.join(IMAGE_EXTENSIONS)}"
            )
        first = _read_rgb(files[0])
        h, w = first.shape[:2]
        return FrameSource(p, "folder", (w, h), files=files, first=first)

    if p.suffix.lower() in IMAGE_EXTENSIONS:
        raise InputError(
            f"input '{p}' is a single image; expected a folder of frames or a video file"
        )
    cap = cv2.VideoCapture(str(p))
    try:
        if not cap.isOpened():
            raise InputError(
                f"cannot open '{p}' as a video; expected a folder of frames or a video file "
                "that OpenCV can read"
            )
        ok, bgr = cap.read()
        if not ok or bgr is None:
            raise InputError(f"'{p}' yields no video frames; expected a video file with at least one frame")
        first = _to_rgb_uint8(bgr, f"frame 0 of video '{p}'")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or None
        # Rewind (reopen: seeking back is not reliable for all backends) and count.
        cap.release()
        cap = cv2.VideoCapture(str(p))
        count = _count_video_frames(cap, p)
    finally:
        cap.release()
    if count < 1:
        raise InputError(f"'{p}' yields no video frames; expected a video file with at least one frame")
    h, w = first.shape[:2]
    return FrameSource(p, "video", (w, h), count=count, fps=fps)


# ----------------------------------------------------------------------------- masks


class MaskSource:
    """A sequence of silhouette masks read from a folder (see :func:`open_masks`).

    Iterating yields ``(index, mask)`` with ``mask`` a ``bool`` array ``(H, W)``
    (``True`` = object). ``mask_source[i]`` reads mask ``i``.

    Attributes:
        path: the folder.
        image_size: ``(W, H)``.
        names: the mask file names, in order.
    """

    def __init__(self, path: Path, files: Sequence[Path], image_size: tuple[int, int]) -> None:
        self.path = path
        self._files = list(files)
        self.image_size = (int(image_size[0]), int(image_size[1]))

    def __len__(self) -> int:
        return len(self._files)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self._files]

    def __repr__(self) -> str:
        w, h = self.image_size
        return f"MaskSource({str(self.path)!r}, masks={len(self)}, size={w}x{h})"

    def __getitem__(self, index: int) -> np.ndarray:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"mask index {index} out of range for {n} masks")
        path = self._files[index % n]
        img = _decode_file(path, cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            # Colour masks: a pixel is object if any colour channel is nonzero (alpha ignored).
            img = img[:, :, :3].max(axis=2) if img.shape[2] >= 3 else img[:, :, 0]
        elif img.ndim != 2:
            raise InputError(f"mask '{path}': unsupported image layout {img.shape}")
        _check_size(img, self.image_size, f"mask '{path}'")
        return img != 0

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i in range(len(self)):
            yield i, self[i]


def open_masks(
    folder: str | os.PathLike,
    *,
    expected_count: int | None = None,
    image_size: tuple[int, int] | None = None,
) -> MaskSource:
    """Open a folder of silhouette masks (nonzero pixel = object).

    Masks are the image files of ``folder`` (natural name order, as for frames); use a
    lossless format (PNG): with JPEG, compression noise would count as object.

    Args:
        folder: the folder.
        expected_count: if given, the number of masks must equal it (the number of
            input frames).
        image_size: if given, ``(W, H)`` every mask must have; otherwise the size of the
            first mask.

    Returns:
        A :class:`MaskSource`. The first mask is decoded now; later masks that are
        corrupt or of another size raise :class:`InputError` when reached.

    Raises:
        InputError: missing folder, no image files, count mismatch, undecodable or
            wrongly sized first mask.
    """
    p = Path(folder)
    if not p.exists():
        raise InputError(f"mask folder '{p}' does not exist")
    if not p.is_dir():
        raise InputError(f"mask path '{p}' is not a folder; expected a folder of mask images")
    files = list_image_files(p)
    if not files:
        raise InputError(
            f"mask folder '{p}' holds no image files; expected PNG masks (nonzero = object)"
        )
    if expected_count is not None and len(files) != int(expected_count):
        raise InputError(
            f"mask folder '{p}' holds {len(files)} masks but the input has "
            f"{int(expected_count)} frames; expected one mask per frame"
        )
    first = _decode_file(files[0], cv2.IMREAD_UNCHANGED)
    size = (first.shape[1], first.shape[0])
    if image_size is not None:
        want = (int(image_size[0]), int(image_size[1]))
        if size != want:
            raise InputError(
                f"mask '{files[0]}' has size {size[0]}x{size[1]} (WxH) but the frames are "
                f"{want[0]}x{want[1]}; masks must have the frames' size"
            )
    return MaskSource(p, files, size)
