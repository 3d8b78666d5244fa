"""The ``artseg`` command line.

::

    artseg fit INPUT --out DIR [--masks DIR] [--max-parts N] [--quiet] [--debug]
               [--camera orthographic|perspective --intrinsics K.json]
    artseg demo [--out DIR] [--sequence arm|finger|rod] [--seed S] [--frames T]

``fit`` runs active part decomposition on a folder of frames or a video and writes the
results folder of DESIGN.md section 6 (``summary.json``, ``parts.csv``, ``joints.csv``,
``labels/``, ``overlay/``). A folder of 3D point clouds (``.npy`` / ``.ply`` frames and
no images) runs the 3D pipeline (:mod:`torch_artseg.pipeline3d`) instead: 3D joints
(``joints.csv`` with a ``z`` column) and per-point labels (``labels/NNNN.npy``).
``demo`` renders a built-in synthetic sequence into ``DIR/frames``, runs the same
pipeline into ``DIR``, plots the parameters over time into ``DIR/parameters.png`` and
compares the result with the ground truth.

Exit codes: 0 success; 2 bad input or usage (the message is printed as
``artseg: error: ...``, never a traceback), also after an interrupt; 1 an unexpected
internal error (``--debug`` shows its traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["main", "build_parser"]

PROG = "artseg"
SEQUENCES = ("arm", "finger", "rod")
CAMERAS = ("orthographic", "perspective")


class _UsageError(Exception):
    """Bad command-line values found after parsing (reported with exit code 2)."""


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return v


def _frames_count(text: str) -> int:
    v = _positive_int(text)
    if v < 2:
        raise argparse.ArgumentTypeError(f"expected at least 2 frames, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    """The ``artseg`` argument parser (sub-commands ``fit`` and ``demo``)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no summary")
    common.add_argument("--debug", action="store_true",
                        help="debug logging; show the traceback of any error")
    from .segmentation.tracker import TrackerOptions

    defaults = TrackerOptions()
    tuning = argparse.ArgumentParser(add_help=False)
    g = tuning.add_argument_group("tracker options")
    g.add_argument("--max-parts", type=_positive_int, default=None, metavar="N",
                   help=f"most parts the object may be split into (default: {defaults.max_parts})")
    g.add_argument("--iterations", type=_positive_int, default=None, metavar="N",
                   help=f"fitting steps per round and frame (default: {defaults.iterations}; "
                        "fewer is faster, coarser)")
    g.add_argument("--samples", type=_positive_int, default=None, metavar="N",
                   help=f"points sampled on each part model (default: {defaults.n_samples})")
    g.add_argument("--threads", type=_positive_int, default=1, metavar="N",
                   help="CPU threads for torch (default: 1; the per-frame work is many small "
                        "operations, which run fastest on one thread)")
    g.add_argument("--spacing", type=_positive_float, default=None, metavar="PX",
                   help="distance between contour points in pixels (default: perimeter/300, "
                        "clipped to [1, 3])")

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Active part decomposition, shape and motion estimation of an articulated "
                    "object seen in a sequence of frames (Kakadiaris, Metaxas & Bajcsy 1994).",
        epilog="Run 'artseg COMMAND --help' for a command's options. Exit codes: 0 success, "
               "2 bad input or usage, 1 internal error.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    fit = sub.add_parser(
        "fit", parents=[common, tuning], help="fit a folder of frames or a video",
        description="Segment the object in every frame, decompose it into parts, find the joints "
                    "and write the results folder (summary.json, parts.csv, joints.csv, labels/, "
                    "overlay/).",
    )
    fit.add_argument("input", metavar="FRAMES_OR_VIDEO",
                     help="a folder of frames (PNG/JPG..., sorted by name), a video file, or a "
                          "folder of 3D point clouds (.npy (N, 3) arrays or .ply files, sorted by name)")
    fit.add_argument("--out", "-o", required=True, metavar="DIR", help="results folder")
    fit.add_argument("--masks", metavar="DIR", default=None,
                     help="folder of silhouette masks, one per frame (nonzero = object); "
                          "default: separate the object from the background automatically")
    fit.add_argument("--camera", choices=CAMERAS, default="orthographic",
                     help="orthographic (default): the planar 2D path, the motion plane parallel to "
                          "the image; perspective: a calibrated pinhole camera (needs --intrinsics): "
                          "the parts are lifted to 3D on an estimated motion plane and the joints "
                          "solved in 3D (joints.csv gets a z column: the camera depth)")
    fit.add_argument("--intrinsics", metavar="FILE.json", default=None,
                     help="pinhole intrinsics K for --camera perspective: a JSON 3x3 list "
                          "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] (pixels) or {\"K\": [...]}")
    fit.add_argument("--moving-camera", action="store_true",
                     help="the camera moves: do not remember the background seen behind the object "
                          "in earlier frames (by default a fixed camera is assumed, and a background "
                          "blotch the object moves onto is known from before)")
    fit.add_argument("--dark-rim", action="store_true",
                     help="fit the shaded rim that sinks into a dark or grey background, taken back "
                          "by its profile, as the object's outline (Segmenter(dark_rim_in_mask=True); "
                          "by default that rim is labelled but not fitted: fitting it moved the "
                          "joints of other sequences both ways)")
    fit.add_argument("--nearest-labels", action="store_true",
                     help="label the pixels where two joined parts overlap by the nearest part's "
                          "surface always (by default the shading shows, per joint, whether one part "
                          "is drawn over the other, and its whole round end is then labelled its own)")
    fit.add_argument("--keep-border", action="store_true",
                     help="fit the outline along the image border as the object's edge (by default, "
                          "where the object runs out of the picture, those points do not push a part "
                          "of known length back into it, nor are its corners there taken for kinks; "
                          "the planar path only)")
    demo = sub.add_parser(
        "demo", parents=[common, tuning], help="run on a built-in synthetic sequence",
        description="Render a synthetic articulated sequence into DIR/frames, fit it into DIR, "
                    "plot the parameters into DIR/parameters.png and compare with the ground truth.",
    )
    demo.add_argument("--out", "-o", default="artseg_demo", metavar="DIR",
                      help="results folder (default: artseg_demo)")
    demo.add_argument("--sequence", choices=SEQUENCES, default="finger",
                      help="arm: 2-link robot arm; finger: 3-link finger (default); "
                           "rod: an elastic rod that bends without joints")
    demo.add_argument("--seed", type=int, default=3, metavar="S", help="random seed of the synthetic sequence (default 3)")
    demo.add_argument("--frames", type=_frames_count, default=60, metavar="T",
                      help="number of frames (default 60)")
    return parser


# ----------------------------------------------------------------------------- helpers


def _options(args, *, three_d: bool = False):
    """Tracker options from the command line: the 2D tracker's, or the 3D one's
    (``--samples`` N is then a surface grid of N longitudes by N / 5 latitudes)."""
    if three_d:
        from .segmentation.tracker3d import Tracker3DOptions as Options
    else:
        from .segmentation.tracker import TrackerOptions as Options

    changes = {}
    if args.max_parts is not None:
        changes["max_parts"] = args.max_parts
    if args.iterations is not None:
        changes["iterations"] = args.iterations
    if args.samples is not None:
        if args.samples < 8:
            raise _UsageError(f"--samples: expected at least 8 points, got {args.samples}")
        changes["n_samples"] = (max(4, args.samples // 5), args.samples) if three_d else args.samples
    return dataclasses.replace(Options(), **changes)


def _segmenter(args):
    """The frames' segmenter: the default one (None), or one without background memory
    (``--moving-camera``) or with the dark rim's profile test (``--dark-rim``)."""
    options = {}
    if getattr(args, "moving_camera", False):
        options["background_memory"] = 0
    if getattr(args, "dark_rim", False):
        options["dark_rim_in_mask"] = True
    if not options:
        return None
    from .io import Segmenter

    return Segmenter(**options)


def _run(frames, out: Path, args, masks=None):
    from tqdm import tqdm

    from .pipeline import run_sequence

    bar = tqdm(total=len(frames), unit="frame", desc=PROG, file=sys.stderr,
               disable=args.quiet, leave=False, dynamic_ncols=True)
    try:
        return run_sequence(frames, out, masks=masks, options=_options(args), spacing=args.spacing,
                            progress=lambda i, n: bar.update(1), segmenter=_segmenter(args),
                            overlap=not getattr(args, "nearest_labels", False),
                            image_border="keep" if getattr(args, "keep_border", False) else "cut")
    finally:
        bar.close()


def _fmt_xy(xy) -> str:
    if not xy or any(v is None for v in xy):
        return "n/a"
    return f"({xy[0]:.1f}, {xy[1]:.1f})"


def _fmt_xyz(xyz) -> str:
    if not xyz or any(v is None for v in xyz):
        return "n/a"
    return "({:.3g}, {:.3g}, {:.3g})".format(*xyz)


def _print_run(result, out: Path, *, what: str, position, files: str) -> None:
    """The short summary of a run: parts, splits, joints (``position(xy_or_xyz) -> str``)."""
    s = result.summary
    print(f"{PROG}: fitted {what} in {result.seconds:.1f} s ({result.frames_per_second:.2f} frames/s)")
    ids = ", ".join(str(p["id"]) for p in s["parts"])
    print(f"  parts: {len(s['parts'])}" + (f" (ids {ids})" if ids else ""))
    if s["splits"]:
        for sp in s["splits"]:
            print(f"  split: frame {sp['frame']}: part {sp['part']} -> parts {sp['into'][0]}, {sp['into'][1]}")
    else:
        print("  splits: none")
    if s["joints"]:
        for j in s["joints"]:
            a, b = j["parts"]
            print(f"  joint {j['id']}: parts {a}-{b}, established at frame {j['established_frame']}, "
                  f"last position {position(j.get('position'))}")
    else:
        print("  joints: none established")
    print(f"  results: {out}/ ({files})")


def _print_summary(result, out: Path) -> None:
    s = result.summary
    w, h = s["image_size"]
    _print_run(result, out, what=f"{s['frames']} frames ({w}x{h})", position=lambda xy: f"{_fmt_xy(xy)} px",
               files="summary.json, parts.csv, joints.csv, labels/, overlay/")


# ----------------------------------------------------------------------------- commands


def _is_point_cloud_input(path: str) -> bool:
    from .io import list_image_files
    from .io.pointclouds import is_pointcloud_folder

    p = Path(path)
    if not is_pointcloud_folder(p):
        return False
    try:
        return not list_image_files(p)
    except OSError:
        return False


def _print_summary3d(result, out: Path) -> None:
    _print_run(result, out, what=f"{result.summary['frames']} point clouds", position=_fmt_xyz,
               files="summary.json, parts.csv, joints.csv, labels/*.npy, overlay/")


def _cmd_fit3d(args) -> int:
    from tqdm import tqdm

    from .io.pointclouds import open_point_clouds
    from .pipeline3d import run_point_cloud_sequence

    if args.masks is not None:
        raise _UsageError("--masks: silhouette masks apply to image frames, not to point clouds")
    if args.spacing is not None:
        raise _UsageError("--spacing: the contour spacing applies to image frames, not to point clouds")
    clouds = open_point_clouds(args.input)
    options = _options(args, three_d=True)
    out = Path(args.out)
    bar = tqdm(total=len(clouds), unit="frame", desc=PROG, file=sys.stderr,
               disable=args.quiet, leave=False, dynamic_ncols=True)
    try:
        result = run_point_cloud_sequence(clouds, out, options=options, progress=lambda i, n: bar.update(1))
    finally:
        bar.close()
    if not args.quiet:
        _print_summary3d(result, out)
    return 0


def _perspective_camera(args):
    """The :class:`PerspectiveCamera` of ``--intrinsics`` (a usage error if missing or bad)."""
    import torch

    from .geometry.projection import PerspectiveCamera, load_intrinsics

    if args.intrinsics is None:
        raise _UsageError("--camera perspective needs --intrinsics FILE.json (K as a 3x3 list)")
    try:
        K = load_intrinsics(args.intrinsics)
    except FileNotFoundError:
        raise _UsageError(f"--intrinsics: '{args.intrinsics}' does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _UsageError(f"--intrinsics: cannot read '{args.intrinsics}': {exc}") from None
    except ValueError as exc:
        raise _UsageError(f"--intrinsics: {exc}") from None
    det = float(torch.linalg.det(K))
    if not math.isfinite(det) or abs(det) <= 1e-12 * float(K.abs().max()) ** 2:
        raise _UsageError(f"--intrinsics: K is not invertible (det = {det:.3g})")
    return PerspectiveCamera(K)


def _run_camera(frames, out: Path, args, camera, masks=None):
    from tqdm import tqdm

    from .pipeline_camera import CameraOptions, run_sequence_camera

    bar = tqdm(total=2 * len(frames), unit="step", desc=PROG, file=sys.stderr,
               disable=args.quiet, leave=False, dynamic_ncols=True)
    try:
        return run_sequence_camera(frames, out, camera=camera, masks=masks,
                                   options=CameraOptions(tracker=_options(args)), spacing=args.spacing,
                                   progress=lambda i, n: bar.update(1), segmenter=_segmenter(args))
    finally:
        bar.close()


def _cmd_fit(args) -> int:
    from .io import open_frames, open_masks

    camera = None
    if getattr(args, "camera", "orthographic") == "perspective":
        camera = _perspective_camera(args)
    elif getattr(args, "intrinsics", None) is not None:
        raise _UsageError("--intrinsics applies to --camera perspective only")
    if _is_point_cloud_input(args.input):
        if camera is not None:
            raise _UsageError("--camera perspective applies to image frames, not to point clouds")
        return _cmd_fit3d(args)
    frames = open_frames(args.input)
    masks = None
    if args.masks is not None:
        masks = open_masks(args.masks, expected_count=len(frames), image_size=frames.image_size)
    out = Path(args.out)
    if camera is not None:
        result = _run_camera(frames, out, args, camera, masks=masks)
    else:
        result = _run(frames, out, args, masks=masks)
    if not args.quiet:
        _print_summary(result, out)
        if camera is not None:
            pl = result.summary["camera"]["plane"]
            print(f"  camera: perspective; motion plane {pl['source']}, tilted {pl['tilt_deg']:.1f} deg "
                  "from the optical axis; joints.csv z = camera depth")
    return 0


def _render(name: str, frames: int, seed: int):
    from .data import elastic_rod, finger_3link, robot_arm_2link

    fn = {"arm": robot_arm_2link, "finger": finger_3link, "rod": elastic_rod}[name]
    return fn(frames=frames, seed=seed)


def _cmd_demo(args) -> int:
    from .io import open_frames
    from .pipeline import compare_to_ground_truth, plot_run, write_synthetic_frames

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output path '{out}' exists and is not a folder")
    say = (lambda *a: None) if args.quiet else print
    say(f"{PROG}: rendering the synthetic '{args.sequence}' sequence ({args.frames} frames, seed {args.seed})")
    seq = _render(args.sequence, args.frames, args.seed)
    frames_dir = out / "frames"
    if frames_dir.is_dir():  # frames of an earlier demo run
        for p in frames_dir.glob("[0-9][0-9][0-9][0-9]*.png"):
            p.unlink()
    write_synthetic_frames(seq, frames_dir)
    result = _run(open_frames(frames_dir), out, args)
    plot = None
    try:
        plot = plot_run(out)
    except ImportError as exc:
        print(f"{PROG}: warning: no plot: {exc}", file=sys.stderr)
    if args.quiet:
        return 0
    _print_summary(result, out)
    cmp = compare_to_ground_truth(seq, out)
    print("ground truth:")
    print(f"  parts: {cmp.true_parts} true, {cmp.found_parts} found")
    if not cmp.joints:
        print(f"  joints: {cmp.true_joints} true, none established")
    for m in cmp.joints:
        if m.true_joint is None:
            print(f"  joint {m.joint}: no true joint left to match (spurious)")
        else:
            print(f"  joint {m.joint} ~ true joint {m.true_joint + 1}: error {m.mean_error:.1f} px mean "
                  f"over {m.frames} frames, {m.last_error:.1f} px at the last frame")
    print("look at:")
    print(f"  {out / 'overlay'}/  the frames with the fitted parts and joints drawn")
    if plot is not None:
        print(f"  {plot}  the parts' angles, bending, fit error and the joints over time")
    print(f"  {frames_dir}/  the input frames")
    return 0


# ----------------------------------------------------------------------------- entry point


def _error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``artseg`` command line; returns the exit code (see the module docstring)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already printed by argparse
        return int(exc.code) if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    debug = bool(getattr(args, "debug", False))
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING,
                        format=f"{PROG}: %(levelname)s: %(name)s: %(message)s")
    if not debug:
        # FFmpeg (inside OpenCV) prints its own lines for a file that is not a video
        # ("moov atom not found"); the command reports such input in its one-line error.
        # Read when OpenCV first opens a video; an explicit setting of the user's stays.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    command = {"fit": _cmd_fit, "demo": _cmd_demo}[args.command]
    from .io import InputError

    import torch

    torch.set_num_threads(args.threads)

    try:
        return command(args)
    except KeyboardInterrupt:
        if debug:
            raise
        out = getattr(args, "out", None)
        _error("interrupted" + (f"; the finished frames' results are in '{out}'" if out else ""))
        return 2
    except (InputError, _UsageError, OSError, ValueError) as exc:
        if debug:
            raise
        msg = str(exc) or type(exc).__name__
        if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in msg:
            msg = f"{msg}: '{exc.filename}'"
        _error(msg)
        return 2
    except Exception as exc:  # an internal error: one line, the traceback with --debug
        if debug:
            raise
        _error(f"internal error ({type(exc).__name__}: {exc}); run again with --debug for the traceback")
        return 1
