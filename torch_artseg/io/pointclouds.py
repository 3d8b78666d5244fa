"""Reading and writing point-cloud sequences: a folder of ``.npy`` or ``.ply`` frames.

A point-cloud sequence is a folder whose frames are files with the extensions of
:data:`POINTCLOUD_EXTENSIONS`, sorted by name in natural order (digit runs compare as
numbers; for zero-padded names this is plain sorted order); hidden files are skipped.

* ``.npy``: a NumPy array ``(N, 3)`` of real numbers (any float or integer dtype),
  the points ``x, y, z``. Object arrays (pickles) are refused.
* ``.ply``: a PLY file (ASCII or binary, read with the ``plyfile`` library) with a
  ``vertex`` element holding ``x``, ``y`` and ``z`` properties; other elements
  (faces, ...) and other vertex properties are ignored.

Clouds come back as ``float64`` arrays ``(N, 3)``; ``N`` may vary from frame to frame.
Everything the user can get wrong (empty folder, unreadable file, wrong shape, NaN or
infinite values, an empty cloud) raises :class:`~torch_artseg.io.frames.InputError`
with a message naming the file. As for image folders, a problem in a single frame is
raised when that frame is reached, so the outputs of the frames before it are kept.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from .frames import InputError, _natural_key
from .results import atomic_write_bytes

__all__ = [
    "POINTCLOUD_EXTENSIONS",
    "PointCloudSource",
    "list_pointcloud_files",
    "is_pointcloud_folder",
    "read_point_cloud",
    "open_point_clouds",
    "write_point_cloud",
    "write_point_cloud_frames",
]

#: File name extensions (lower case) of point-cloud frames.
POINTCLOUD_EXTENSIONS: tuple[str, ...] = (".npy", ".ply")


def list_pointcloud_files(folder: str | os.PathLike) -> list[Path]:
    """Point-cloud files directly inside ``folder`` (``.npy`` / ``.ply``, any case),
    sorted by name in natural order; hidden files are skipped."""
    folder = Path(folder)
    files = [p for p in folder.iterdir()
             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in POINTCLOUD_EXTENSIONS]
    files.sort(key=lambda p: _natural_key(p.name))
    return files


def is_pointcloud_folder(path: str | os.PathLike) -> bool:
    """True when ``path`` is a folder holding at least one ``.npy`` / ``.ply`` file."""
    p = Path(path)
    try:
        return p.is_dir() and bool(list_pointcloud_files(p))
    except OSError:
        return False


def _check_cloud(arr: np.ndarray, name: str) -> np.ndarray:
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise InputError(f"{name}: expected an array of real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected an array of shape (N, 3) (points x, y, z), got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise InputError(f"{name}: the point cloud is empty (0 points)")
    out = arr.astype(np.float64, copy=False)
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: {int(bad.sum())} of {len(out)} points hold NaN or infinite coordinates "
                         f"(first at row {int(np.flatnonzero(bad)[0])})")
    return np.ascontiguousarray(out)


_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK"


def _read_npy(path: Path) -> np.ndarray:
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(_NPY_MAGIC))
    except OSError as exc:
        raise InputError(f"cannot read point-cloud file '{path}': {exc.strerror or exc}") from None
    # NumPy reads any file that is neither .npy nor .npz as a pickle, and with pickles
    # refused its message speaks of pickled data: say what the file is not instead
    if not head.startswith(_NPY_MAGIC) and not head.startswith(_ZIP_MAGIC):
        raise InputError(f"'{path}': not a NumPy .npy file (it does not begin with the .npy magic "
                         f"string; corrupt, or another format under a .npy name)")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:  # object arrays, or a corrupt header
        raise InputError(f"cannot read '{path}' as a NumPy array of points: {exc}") from None
    except OSError as exc:
        raise InputError(f"cannot read point-cloud file '{path}': {exc.strerror or exc}") from None
    except Exception as exc:  # truncated data and the like
        raise InputError(f"cannot read '{path}' as a NumPy array of points ({type(exc).__name__}: {exc})") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive saved under a .npy name
        raise InputError(f"'{path}': expected a single .npy array, got {type(arr).__name__}")
    return _check_cloud(arr, f"'{path}'")


def _read_ply(path: Path) -> np.ndarray:
    try:
        from plyfile import PlyData
    except ImportError:  # pragma: no cover - a declared dependency
        raise InputError("reading .ply files needs the 'plyfile' package: pip install plyfile") from None
    try:
        with open(path, "rb") as f:
            ply = PlyData.read(f)
    except OSError as exc:
        raise InputError(f"cannot read point-cloud file '{path}': {exc.strerror or exc}") from None
    except Exception as exc:  # plyfile raises various errors on malformed files
        raise InputError(f"cannot read '{path}' as a PLY file ({type(exc).__name__}: {exc})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise InputError(f"'{path}': expected a PLY 'vertex' element, found elements {names}")
    v = ply["vertex"].data
    fields = v.dtype.names or ()
    missing = [c for c in ("x", "y", "z") if c not in fields]
    if missing:
        raise InputError(f"'{path}': the PLY vertices lack the properties {missing} (have {list(fields)})")
    try:
        arr = np.stack([np.asarray(v[c], dtype=np.float64) for c in ("x", "y", "z")], axis=-1)
    except (TypeError, ValueError) as exc:
        raise InputError(f"'{path}': PLY vertex coordinates are not numbers ({exc})") from None
    return _check_cloud(arr.reshape(-1, 3), f"'{path}'")


def read_point_cloud(path: str | os.PathLike) -> np.ndarray:
    """Read one point-cloud file (``.npy`` or ``.ply``, see the module docstring).

    Returns:
        ``float64 (N, 3)`` points, ``N >= 1``, all finite.

    Raises:
        InputError: the file is missing or unreadable, has another extension, holds no
            points, not ``(N, 3)`` real numbers, or NaN / infinite values.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in POINTCLOUD_EXTENSIONS:
        raise InputError(f"'{p}': unsupported point-cloud file type {p.suffix!r}; expected "
                         f"{' or '.join(POINTCLOUD_EXTENSIONS)}")
    if not p.is_file():
        raise InputError(f"point-cloud file '{p}' does not exist")
    return _read_npy(p) if ext == ".npy" else _read_ply(p)


class PointCloudSource:
    """A sequence of point clouds read lazily from a folder (see :func:`open_point_clouds`).

    Iterating yields ``(index, points)`` with ``points`` ``float64 (N, 3)``; a file is
    read (and checked) when it is reached. ``image_size`` is None (there are no images).

    Attributes:
        path: the folder. files: the frame files in order. names: their file names.
    """

    image_size = None

    def __init__(self, path: Path, files: Sequence[Path]) -> None:
        self.path = Path(path)
        self.files = list(files)

    def __len__(self) -> int:
        return len(self.files)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.files]

    def __getitem__(self, index: int) -> np.ndarray:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        return read_point_cloud(self.files[index % n])

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i, p in enumerate(self.files):
            yield i, read_point_cloud(p)

    def __repr__(self) -> str:
        return f"PointCloudSource({str(self.path)!r}, frames={len(self)})"


def open_point_clouds(folder: str | os.PathLike) -> PointCloudSource:
    """Open a folder of point-cloud frames (``.npy`` / ``.ply``, sorted by name).

    The first frame is read at once, so that an unreadable first file is reported
    before any work starts; the others are read while iterating.

    Raises:
        InputError: the folder does not exist, is not a folder, holds no ``.npy`` /
            ``.ply`` file, or its first file is not a valid cloud.
    """
    p = Path(folder)
    if not p.exists():
        raise InputError(f"input '{p}' does not exist; expected a folder of .npy or .ply point clouds")
    if not p.is_dir():
        raise InputError(f"input '{p}' is not a folder; expected a folder of .npy or .ply point clouds")
    try:
        files = list_pointcloud_files(p)
    except OSError as exc:
        raise InputError(f"cannot list the folder '{p}': {exc.strerror or exc}") from None
    if not files:
        raise InputError(f"the folder '{p}' holds no point clouds (files ending in "
                         f"{', '.join(POINTCLOUD_EXTENSIONS)})")
    read_point_cloud(files[0])
    return PointCloudSource(p, files)


def _ply_bytes(points: np.ndarray, labels: np.ndarray | None) -> bytes:
    from plyfile import PlyData, PlyElement

    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")] + ([("label", "u1")] if labels is not None else [])
    v = np.empty(len(points), dtype=fields)
    v["x"], v["y"], v["z"] = points[:, 0], points[:, 1], points[:, 2]
    if labels is not None:
        v["label"] = labels
    buf = io.BytesIO()
    PlyData([PlyElement.describe(v, "vertex")], text=False).write(buf)
    return buf.getvalue()


def write_point_cloud(path: str | os.PathLike, points: object, *, labels: object = None) -> Path:
    """Write one cloud atomically as ``.npy`` (float64 ``(N, 3)``) or binary ``.ply``.

    Args:
        path: target file; its extension picks the format.
        points: ``(N, 3)`` finite real coordinates, ``N >= 1``.
        labels: optional ``(N,)`` uint8 per-point labels, stored as a ``label`` vertex
            property (``.ply`` only; ignored for ``.npy``).

    Returns:
        The target path.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in POINTCLOUD_EXTENSIONS:
        raise ValueError(f"path: expected a name ending in {' or '.join(POINTCLOUD_EXTENSIONS)}, got {p.name!r}")
    arr = np.asarray(points)
    try:
        arr = _check_cloud(arr, "points")
    except InputError as exc:
        raise ValueError(str(exc)) from None
    if ext == ".npy":
        buf = io.BytesIO()
        np.save(buf, arr, allow_pickle=False)
        return atomic_write_bytes(p, buf.getvalue())
    lab = None
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != (len(arr),):
            raise ValueError(f"labels: expected shape ({len(arr)},), got {lab.shape}")
        lab = lab.astype(np.uint8)
    return atomic_write_bytes(p, _ply_bytes(arr, lab))


def write_point_cloud_frames(clouds: object, folder: str | os.PathLike, *, fmt: str = "npy") -> list[Path]:
    """Write a sequence of clouds as ``folder/NNNN.npy`` (or ``.ply``), 4-digit index from 0.

    Args:
        clouds: a :class:`~torch_artseg.data.synthetic3d.PointCloudSequence` (its
            ``points``), an array ``(T, N, 3)`` or a sequence of ``(N_t, 3)`` arrays.
        folder: created if needed.
        fmt: ``"npy"`` (default) or ``"ply"``.

    Returns:
        The written paths in frame order.
    """
    if fmt not in ("npy", "ply"):
        raise ValueError(f"fmt: expected 'npy' or 'ply', got {fmt!r}")
    frames = getattr(clouds, "points", clouds)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_point_cloud(folder / f"{i:04d}.{fmt}", np.asarray(c)) for i, c in enumerate(frames)]
