"""Input/output: frames, masks, silhouettes, contours, drawing and the results folder.

This subpackage is the only place of ``torch_artseg`` that uses OpenCV (``cv2``). Arrays
are numpy: frames ``uint8 (H, W, 3)`` RGB, masks ``bool (H, W)``, points ``float64
(N, 2)`` as ``(x, y)`` pixel coordinates with the origin at the centre of the top-left
pixel.
"""

from .contours import (
    contour_normals,
    contour_tangent_angles,
    extract_contour,
    points_away_from,
    points_inside_image,
    resample_contour,
    signed_area,
)
from .draw import PALETTE, colorize_labels, draw_overlay, labels_from_parts, part_color
from .frames import (
    IMAGE_EXTENSIONS,
    FrameSource,
    InputError,
    MaskSource,
    list_image_files,
    open_frames,
    open_masks,
)
from .results import (
    JOINT_COLUMNS,
    SUMMARY_VERSION,
    ResultsWriter,
    atomic_write_bytes,
    atomic_write_text,
    validate_summary,
    write_csv,
    write_png,
)
from .silhouette import Segmentation, Segmenter, foreground_score, segment_foreground

__all__ = [
    # frames
    "InputError",
    "IMAGE_EXTENSIONS",
    "FrameSource",
    "MaskSource",
    "open_frames",
    "open_masks",
    "list_image_files",
    # silhouettes
    "Segmentation",
    "Segmenter",
    "segment_foreground",
    "foreground_score",
    # contours
    "extract_contour",
    "points_away_from",
    "points_inside_image",
    "resample_contour",
    "signed_area",
    "contour_normals",
    "contour_tangent_angles",
    # results
    "SUMMARY_VERSION",
    "JOINT_COLUMNS",
    "ResultsWriter",
    "atomic_write_bytes",
    "atomic_write_text",
    "write_png",
    "write_csv",
    "validate_summary",
    # drawing
    "PALETTE",
    "part_color",
    "draw_overlay",
    "labels_from_parts",
    "colorize_labels",
]
