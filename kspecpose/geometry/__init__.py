"""Pure, batched, differentiable pose geometry.

Convention (used everywhere in kspecpose, written down once here):

- A pose is object-to-camera, as BOP's ``cam_R_m2c`` / ``cam_t_m2c``:
  ``x_cam = R @ x_obj + t`` with ``R: (B, 3, 3)`` and ``t: (B, 3)``.
- Lengths are millimetres unless a name says otherwise (``*_m`` for metres).
- The camera is an OpenCV pinhole ``K: (B, 3, 3)``: x right, y down, z forward;
  pixel centres sit at integer coordinates, so pixel ``(u, v)`` covers
  ``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]`` and ``K @ x_cam / z`` lands on the
  pixel that covers the point.
- Boxes are ``(B, 4)`` as ``(x1, y1, x2, y2)`` in continuous pixel coordinates
  of that same convention (a box hugging pixels ``0..W-1`` is
  ``(-0.5, -0.5, W - 0.5, H - 0.5)``). BOP's ``(x, y, w, h)`` integer boxes
  are converted at the data boundary with :func:`bop_bbox_to_box`.
- Symmetries are in BOP ``models_info.json`` form.
"""

from kspecpose.geometry.camera import project_points, transform_points
from kspecpose.geometry.crops import (
    CROP_BOXES,
    bop_bbox_to_box,
    box_in_crop,
    box_to_bop_bbox,
    crop_and_resize,
    crop_box_from_pose,
    crop_scale,
    crop_intrinsics,
    projected_box,
    refine_crop_box,
    square_box,
    translation_from_box,
)
from kspecpose.geometry.pose_update import apply_pose_delta, pose_delta
from kspecpose.geometry.symmetry import (
    bop_symmetry_step_deg,
    canonical_pose,
    symmetry_transforms,
)
from kspecpose.geometry.viewpoints import ViewpointBins, fibonacci_sphere

__all__ = [
    "CROP_BOXES",
    "ViewpointBins",
    "apply_pose_delta",
    "bop_bbox_to_box",
    "bop_symmetry_step_deg",
    "box_in_crop",
    "box_to_bop_bbox",
    "canonical_pose",
    "crop_and_resize",
    "crop_box_from_pose",
    "crop_scale",
    "crop_intrinsics",
    "fibonacci_sphere",
    "pose_delta",
    "project_points",
    "projected_box",
    "refine_crop_box",
    "square_box",
    "symmetry_transforms",
    "transform_points",
    "translation_from_box",
]
