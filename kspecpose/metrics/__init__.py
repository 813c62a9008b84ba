"""6D pose metrics with the bop_toolkit definitions, batched in torch.

Convention: object-to-camera poses ``R (B, 3, 3)``, ``t (B, 3)`` in mm (BOP ``cam_R_m2c``),
arguments in bop_toolkit order ``(R_est, t_est, R_gt, t_gt, [K,] points[, sym_R, sym_t])``.
"""

from kspecpose.metrics.nearest_neighbours import nearest_distances
from kspecpose.metrics.pose_accuracy import PoseAccuracy, PoseAccuracyResult
from kspecpose.metrics.pose_errors import add, add_s, mspd, mssd, rotation_error_deg, translation_error
from kspecpose.metrics.recall import AUCCurve, auc_curve, success_rate
from kspecpose.metrics.symmetry_sets import pad_symmetries

__all__ = [
    "AUCCurve",
    "PoseAccuracy",
    "PoseAccuracyResult",
    "add",
    "add_s",
    "auc_curve",
    "mspd",
    "mssd",
    "nearest_distances",
    "pad_symmetries",
    "rotation_error_deg",
    "success_rate",
    "translation_error",
]
