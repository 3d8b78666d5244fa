"""Writing the results folder of ``artseg fit INPUT --out DIR`` (DESIGN.md section 6).

Layout written by :class:`ResultsWriter`::

    DIR/summary.json        run summary (see :func:`validate_summary`)
    DIR/parts.csv           frame,part,<pose/shape/bending/rms columns>  one row per frame per live part
    DIR/joints.csv          frame,joint,part_a,part_b,x,y[,z]            one row per frame per established joint
    DIR/labels/NNNN.png     uint8 label image: 0 = background, else the part id
                            (point clouds: labels/NNNN.npy, uint8 (N,) per-point part ids)
    DIR/overlay/NNNN.png    the frame with the fitted models and joints drawn (RGB)

``NNNN`` is the frame index from 0, zero-padded to 4 digits (more digits past 9999).
Every file is written atomically: the bytes go to a temporary file in the same folder,
which is then renamed over the target (``os.replace``). A crash therefore never leaves a
half-written file, and the CSV files, rewritten in full after each frame, always hold
exactly the frames that were finished. Pixel coordinates are ``(x, y)``, origin at the
centre of the top-left pixel.
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import cv2
import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "write_png",
    "write_csv",
    "validate_summary",
    "ResultsWriter",
    "SUMMARY_VERSION",
    "JOINT_COLUMNS",
]

#: Value of ``summary["version"]`` written by this library.
SUMMARY_VERSION = 1
#: Header of ``joints.csv`` for 2-D joints (a ``z`` column is appended for 3-D joints).
JOINT_COLUMNS: tuple[str, ...] = ("frame", "joint", "part_a", "part_b", "x", "y")

_TMP_PREFIX = ".artseg-tmp-"


# ----------------------------------------------------------------------------- atomic files


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + rename).

    Args:
        path: target file; its folder must exist.
        data: the bytes.
        fsync: also flush the file to disk before the rename (durability against power
            loss; slower). Default False: atomic against process crashes.

    Returns:
        The target path. On any error the temporary file is removed and the previous
        content of ``path`` (if any) is left untouched.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX, suffix=path.suffix, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str, *, fsync: bool = False) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically; see
    :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def write_png(path: str | os.PathLike, image: np.ndarray, *, fsync: bool = False, compression: int = 1) -> Path:
    """Encode an image as PNG and write it atomically.

    Args:
        path: target file (``.png``).
        image: ``uint8`` or ``uint16`` array ``(H, W)`` (gray / labels), ``(H, W, 3)``
            **RGB** or ``(H, W, 4)`` RGBA.
        compression: zlib level 0-9 (default 1: fast, files a little larger than
            OpenCV's default 3; PNG is lossless at every level).

    Returns:
        The target path.
    """
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"image: expected dtype uint8 or uint16, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim != 2:
        raise ValueError(f"image: expected shape (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    if not (isinstance(compression, int) and 0 <= compression <= 9):
        raise ValueError(f"compression: expected an int in 0..9, got {compression!r}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise OSError(f"could not encode PNG for '{path}'")
    return atomic_write_bytes(path, buf.tobytes(), fsync=fsync)


def _cell(v: Any) -> Any:
    """A CSV cell: ints as ints, floats with 10 significant digits, None as empty."""
    if v is None:
        return ""
    if hasattr(v, "item") and callable(v.item) and getattr(v, "ndim", 0) == 0:
        v = v.item()  # numpy / torch scalars
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        return format(float(v), ".10g")
    return v


def _format_rows(rows: Iterable[Mapping[str, Any]], columns: Sequence[str], what: str) -> list[str]:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    colset = set(columns)
    for row in rows:
        keys = set(row.keys())
        if keys != colset:
            missing = [c for c in columns if c not in keys]
            extra = [k for k in row.keys() if k not in colset]
            raise ValueError(
                f"{what}: row keys do not match the columns {list(columns)}"
                + (f"; missing {missing}" if missing else "")
                + (f"; unexpected {extra}" if extra else "")
            )
        writer.writerow([_cell(row[c]) for c in columns])
    return buf.getvalue().splitlines(keepends=True)


def _header(columns: Sequence[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(list(columns))
    return buf.getvalue()


def write_csv(
    path: str | os.PathLike,
    rows: Iterable[Mapping[str, Any]],
    *,
    columns: Sequence[str] | None = None,
    fsync: bool = False,
) -> Path:
    """Write dict rows as a CSV file atomically.

    Args:
        path: target file.
        rows: mappings with the same keys.
        columns: column order; default: the first row's keys in order. With no rows and
            no columns an empty file is written.

    Returns:
        The target path. Raises ``ValueError`` if a row's keys differ from the columns.
    """
    rows = list(rows)
    if columns is None:
        columns = list(rows[0].keys()) if rows else []
    columns = list(columns)
    text = (_header(columns) if columns else "") + "".join(_format_rows(rows, columns, str(path)))
    return atomic_write_text(path, text, fsync=fsync)


# ----------------------------------------------------------------------------- summary


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def validate_summary(summary: Mapping[str, Any], *, image_size: tuple[int, int] | None = None,
                     allow_null_image_size: bool = False) -> None:
    """Check a summary against the results contract (DESIGN.md section 6).

    Required keys: ``version`` (== :data:`SUMMARY_VERSION`), ``frames`` (int >= 0),
    ``image_size`` ``[W, H]`` (positive ints; equal to ``image_size`` if given; ``None``
    is accepted only with ``allow_null_image_size=True``, for point-cloud inputs),
    ``parts`` ``[{"id": int > 0, "parent": int > 0 | None, "created_frame": int >= 0}]``
    (unique ids), ``splits`` ``[{"frame": int >= 0, "part": int > 0, "into": [int > 0,
    int > 0]}]``, ``joints`` ``[{"id": int > 0, "parts": [int > 0, int > 0],
    "established_frame": int >= 0}]`` and ``timing`` ``{"seconds": float >= 0,
    "frames_per_second": float >= 0}`` (finite). Extra keys are allowed.

    Raises:
        ValueError: naming the first offending entry.
    """
    if not isinstance(summary, Mapping):
        raise ValueError(f"summary: expected a dict, got {type(summary).__name__}")

    def need(obj: Mapping, key: str, where: str) -> Any:
        if key not in obj:
            raise ValueError(f"summary: {where} is missing the key {key!r}")
        return obj[key]

    def int_at(v: Any, where: str, lo: int) -> None:
        if not _is_int(v) or int(v) < lo:
            raise ValueError(f"summary: {where} must be an int >= {lo}, got {v!r}")

    def pair_at(v: Any, where: str) -> None:
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise ValueError(f"summary: {where} must be a list of two part ids, got {v!r}")
        for i, x in enumerate(v):
            int_at(x, f"{where}[{i}]", 1)

    def list_at(key: str) -> list:
        v = need(summary, key, "the top level")
        if not isinstance(v, (list, tuple)):
            raise ValueError(f"summary: {key!r} must be a list, got {type(v).__name__}")
        for i, e in enumerate(v):
            if not isinstance(e, Mapping):
                raise ValueError(f"summary: {key}[{i}] must be a dict, got {type(e).__name__}")
        return list(v)

    version = need(summary, "version", "the top level")
    if not _is_int(version) or int(version) != SUMMARY_VERSION:
        raise ValueError(f"summary: 'version' must be {SUMMARY_VERSION}, got {version!r}")
    int_at(need(summary, "frames", "the top level"), "'frames'", 0)
    size = need(summary, "image_size", "the top level")
    if size is None and allow_null_image_size:
        pass
    elif not isinstance(size, (list, tuple)) or len(size) != 2 or not all(_is_int(s) and s > 0 for s in size):
        raise ValueError(f"summary: 'image_size' must be [W, H] with positive ints, got {size!r}")
    elif image_size is not None and tuple(int(s) for s in size) != tuple(int(s) for s in image_size):
        raise ValueError(
            f"summary: 'image_size' {list(size)} differs from the frames' size {list(image_size)}"
        )
    seen: set[int] = set()
    for i, p in enumerate(list_at("parts")):
        where = f"parts[{i}]"
        int_at(need(p, "id", where), f"{where}.id", 1)
        if int(p["id"]) in seen:
            raise ValueError(f"summary: {where}.id {p['id']} appears twice; part ids must be unique")
        seen.add(int(p["id"]))
        parent = need(p, "parent", where)
        if parent is not None:
            int_at(parent, f"{where}.parent", 1)
        int_at(need(p, "created_frame", where), f"{where}.created_frame", 0)
    for i, s in enumerate(list_at("splits")):
        where = f"splits[{i}]"
        int_at(need(s, "frame", where), f"{where}.frame", 0)
        int_at(need(s, "part", where), f"{where}.part", 1)
        pair_at(need(s, "into", where), f"{where}.into")
    for i, j in enumerate(list_at("joints")):
        where = f"joints[{i}]"
        int_at(need(j, "id", where), f"{where}.id", 1)
        pair_at(need(j, "parts", where), f"{where}.parts")
        int_at(need(j, "established_frame", where), f"{where}.established_frame", 0)
    timing = need(summary, "timing", "the top level")
    if not isinstance(timing, Mapping):
        raise ValueError(f"summary: 'timing' must be a dict, got {type(timing).__name__}")
    for key in ("seconds", "frames_per_second"):
        v = need(timing, key, "'timing'")
        if not _is_real(v) or not math.isfinite(float(v)) or float(v) < 0:
            raise ValueError(f"summary: timing.{key} must be a finite number >= 0, got {v!r}")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "tolist"):  # torch tensors
        return o.tolist()
    raise TypeError(f"summary: value of type {type(o).__name__} is not JSON serialisable")


# ----------------------------------------------------------------------------- writer


class ResultsWriter:
    """Writes the results folder, frame by frame (layout in the module docstring).

    Args:
        out_dir: the results folder ``DIR``; created with ``labels/`` and ``overlay/``.
        image_size: ``(W, H)`` of the frames; labels and overlays must have it. ``None``
            (only with ``labels_format="npy"``): no images (point-cloud input); the
            summary's ``image_size`` may then be null and overlays may have any size.
        joint_dim: 2 (``joints.csv`` columns ``frame,joint,part_a,part_b,x,y``) or 3
            (an extra ``z`` column).
        part_columns: optional column names of ``parts.csv``; by default the keys of the
            first row passed to :meth:`add_part_rows`. Either way ``frame`` and ``part``
            come first, the other columns keep their order.
        clean: remove outputs of an earlier run in ``DIR`` (only files this writer would
            write: ``summary.json``, ``parts.csv``, ``joints.csv``, ``labels/NNNN.png``
            and ``labels/NNNN.npy``, ``overlay/NNNN.png`` and stale temporary files).
            Default True, so that the folder describes one run.
        fsync: flush each file to disk before renaming it (default False).
        labels_format: ``"png"`` (default: ``labels/NNNN.png`` label images) or ``"npy"``
            (``labels/NNNN.npy``: uint8 ``(N,)`` per-point part ids of a point cloud).

    ``parts.csv`` and ``joints.csv`` exist (header only) from the start and are
    rewritten atomically by each :meth:`add_part_rows` / :meth:`add_joint_rows` call.
    """

    LABELS = "labels"
    OVERLAY = "overlay"

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        image_size: tuple[int, int] | None,
        joint_dim: int = 2,
        part_columns: Sequence[str] | None = None,
        clean: bool = True,
        fsync: bool = False,
        labels_format: str = "png",
    ) -> None:
        if labels_format not in ("png", "npy"):
            raise ValueError(f"labels_format: expected 'png' or 'npy', got {labels_format!r}")
        self.labels_format = labels_format
        if image_size is None and labels_format != "npy":
            raise ValueError("image_size: expected (W, H) with positive ints (None only with labels_format='npy')")
        if image_size is not None and (
            not isinstance(image_size, (tuple, list))
            or len(image_size) != 2
            or not all(_is_int(s) and s > 0 for s in image_size)
        ):
            raise ValueError(f"image_size: expected (W, H) with positive ints, got {image_size!r}")
        if joint_dim not in (2, 3):
            raise ValueError(f"joint_dim: expected 2 or 3, got {joint_dim!r}")
        self.out_dir = Path(out_dir)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.joint_dim = joint_dim
        self.fsync = bool(fsync)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise NotADirectoryError(f"output path '{self.out_dir}' exists and is not a folder")
        self.labels_dir = self.out_dir / self.LABELS
        self.overlay_dir = self.out_dir / self.OVERLAY
        for d in (self.out_dir, self.labels_dir, self.overlay_dir):
            d.mkdir(parents=True, exist_ok=True)
        if clean:
            self._clean()
        self.joint_columns: tuple[str, ...] = JOINT_COLUMNS + (("z",) if joint_dim == 3 else ())
        self.part_columns: tuple[str, ...] | None = None
        if part_columns is not None:
            self.part_columns = self._order_part_columns(list(part_columns))
        self._part_lines: list[str] = []
        self._joint_lines: list[str] = []
        self.frames_written: set[int] = set()
        self._write_parts()
        self._write_joints()

    # -- paths
    @property
    def summary_path(self) -> Path:
        return self.out_dir / "summary.json"

    @property
    def parts_path(self) -> Path:
        return self.out_dir / "parts.csv"

    @property
    def joints_path(self) -> Path:
        return self.out_dir / "joints.csv"

    @staticmethod
    def frame_name(index: int) -> str:
        """File name of frame ``index``: ``NNNN.png`` (4-digit zero-padded)."""
        return f"{int(index):04d}.png"

    def label_path(self, index: int) -> Path:
        if self.labels_format == "npy":
            return self.labels_dir / f"{int(index):04d}.npy"
        return self.labels_dir / self.frame_name(index)

    def overlay_path(self, index: int) -> Path:
        return self.overlay_dir / self.frame_name(index)

    def _clean(self) -> None:
        frame_re = re.compile(r"^\d{4,}\.png$")
        npy_re = re.compile(r"^\d{4,}\.npy$")
        for d in (self.labels_dir, self.overlay_dir):
            for p in d.iterdir():
                if p.is_file() and (frame_re.match(p.name) or p.name.startswith(_TMP_PREFIX)
                                    or (d == self.labels_dir and npy_re.match(p.name))):
                    p.unlink()
        for p in self.out_dir.iterdir():
            if p.is_file() and (
                p.name in ("summary.json", "parts.csv", "joints.csv") or p.name.startswith(_TMP_PREFIX)
            ):
                p.unlink()

    # -- frames
    def write_frame(self, index: int, *, labels: np.ndarray, overlay: np.ndarray | None) -> None:
        """Write ``labels/NNNN.png`` (or ``.npy``) and ``overlay/NNNN.png`` for frame ``index``.

        Args:
            index: frame index (int >= 0).
            labels: ``uint8 (H, W)``: 0 = background, else the part id; with
                ``labels_format="npy"``: ``uint8 (N,)``, the part id of each point.
            overlay: ``uint8 (H, W, 3)`` RGB (any size when ``image_size`` is None);
                None writes no overlay (only with ``labels_format="npy"``).
        """
        if not _is_int(index) or index < 0:
            raise ValueError(f"index: expected an int >= 0, got {index!r}")
        if self.labels_format == "npy":
            self._write_point_frame(int(index), labels, overlay)
            return
        w, h = self.image_size
        labels = np.asarray(labels)
        overlay = np.asarray(overlay)
        if labels.dtype != np.uint8:
            raise TypeError(f"labels: expected dtype uint8, got {labels.dtype}")
        if labels.shape != (h, w):
            raise ValueError(f"labels: expected shape ({h}, {w}), got {labels.shape}")
        if overlay.dtype != np.uint8:
            raise TypeError(f"overlay: expected dtype uint8, got {overlay.dtype}")
        if overlay.shape != (h, w, 3):
            raise ValueError(f"overlay: expected shape ({h}, {w}, 3), got {overlay.shape}")
        write_png(self.label_path(index), labels, fsync=self.fsync)
        write_png(self.overlay_path(index), overlay, fsync=self.fsync)
        self.frames_written.add(int(index))

    def _write_point_frame(self, index: int, labels: np.ndarray, overlay: np.ndarray | None) -> None:
        labels = np.asarray(labels)
        if labels.dtype != np.uint8:
            raise TypeError(f"labels: expected dtype uint8, got {labels.dtype}")
        if labels.ndim != 1:
            raise ValueError(f"labels: expected shape (N,) (one id per point), got {labels.shape}")
        if overlay is not None:
            overlay = np.asarray(overlay)
            if overlay.dtype != np.uint8:
                raise TypeError(f"overlay: expected dtype uint8, got {overlay.dtype}")
            if overlay.ndim != 3 or overlay.shape[2] != 3:
                raise ValueError(f"overlay: expected shape (H, W, 3), got {overlay.shape}")
            if self.image_size is not None and overlay.shape[:2] != (self.image_size[1], self.image_size[0]):
                w, h = self.image_size
                raise ValueError(f"overlay: expected shape ({h}, {w}, 3), got {overlay.shape}")
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(labels), allow_pickle=False)
        atomic_write_bytes(self.label_path(index), buf.getvalue(), fsync=self.fsync)
        if overlay is not None:
            write_png(self.overlay_path(index), overlay, fsync=self.fsync)
        self.frames_written.add(index)

    # -- CSV tables
    @staticmethod
    def _order_part_columns(cols: list[str]) -> tuple[str, ...]:
        if "frame" not in cols or "part" not in cols:
            raise ValueError(f"parts.csv: columns must include 'frame' and 'part', got {cols}")
        if len(set(cols)) != len(cols):
            raise ValueError(f"parts.csv: duplicate column names in {cols}")
        return ("frame", "part") + tuple(c for c in cols if c not in ("frame", "part"))

    def _write_parts(self) -> None:
        header = _header(self.part_columns if self.part_columns is not None else ("frame", "part"))
        atomic_write_text(self.parts_path, header + "".join(self._part_lines), fsync=self.fsync)

    def _write_joints(self) -> None:
        header = _header(self.joint_columns)
        atomic_write_text(self.joints_path, header + "".join(self._joint_lines), fsync=self.fsync)

    def add_part_rows(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append rows to ``parts.csv`` and rewrite it atomically.

        Each row maps column name to value: ``frame``, ``part`` and the part's pose,
        shape, bending parameters and rms error of fit (e.g. ``cx, cy, angle, a0, a1,
        a2, eps, b0, b1, b2, rms``); all rows need the same keys (those of the first row
        ever given, or ``part_columns``). Numbers: ints as ints, floats with 10
        significant digits.
        """
        rows = list(rows)
        if not rows:
            return
        if self.part_columns is None:
            self.part_columns = self._order_part_columns(list(rows[0].keys()))
        lines = _format_rows(rows, self.part_columns, "parts.csv")
        self._part_lines.extend(lines)
        self._write_parts()

    def add_joint_rows(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append rows to ``joints.csv`` and rewrite it atomically.

        Each row has exactly the keys ``frame, joint, part_a, part_b, x, y`` (plus ``z``
        when ``joint_dim == 3``); ``x, y`` are pixel coordinates of the joint (3-D
        joints: ``x, y, z`` in the units of the point clouds).
        """
        rows = list(rows)
        if not rows:
            return
        lines = _format_rows(rows, self.joint_columns, "joints.csv")
        self._joint_lines.extend(lines)
        self._write_joints()

    # -- summary
    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        """Validate ``summary`` (:func:`validate_summary`, including the writer's
        ``image_size``) and write ``summary.json`` atomically (indented JSON).

        Raises:
            ValueError: the summary does not follow the contract; nothing is written.
        """
        validate_summary(summary, image_size=self.image_size, allow_null_image_size=self.image_size is None)
        try:
            text = json.dumps(summary, indent=2, default=_json_default, allow_nan=False)
        except ValueError as exc:
            raise ValueError(f"summary: {exc}") from None
        return atomic_write_text(self.summary_path, text + "\n", fsync=self.fsync)
