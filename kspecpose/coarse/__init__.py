"""Training-free coarse pose: oriented chamfer matching against edge templates over the viewpoint bins.

``TemplateMatcher(models)`` renders (or loads from its on-disk cache) the visible sharp-edge and
silhouette templates of each object for every (viewpoint, in-plane) bin of
:class:`~kspecpose.geometry.ViewpointBins`, sharing templates between symmetric equivalents, and
matches a crop with its box in one batched gather over all templates::

    matcher = TemplateMatcher(builtin_models())          # templates built or read from the cache
    res = matcher.match(image, box, K, obj_id=1, k=5)   # TemplateMatch: R (k,3,3), t (k,3), scores (k,)
"""

from kspecpose.coarse.cascade import CascadeResult, CascadeSettings, TemplateCascade
from kspecpose.coarse.duel import duel_scores
from kspecpose.coarse.hypotheses import pose_nms, rod_axis, spin_angles, spin_poses, tilt_poses
from kspecpose.coarse.verify import (
    PoseVerifier,
    Verification,
    VerifySettings,
    VerifyView,
    calibrate,
    calibrated,
    edge_weight,
    keep_better,
)
from kspecpose.coarse.bin_hits import symmetric_rotation_error_deg, within_one_bin
from kspecpose.edges import edge_orientation, image_edges, orientation_channel, oriented_distance_maps
from kspecpose.coarse.matcher import MatchSettings, TemplateMatch, TemplateMatcher, chamfer_scores, ray_rotation
from kspecpose.coarse.template_cache import (
    TemplateCacheError,
    default_cache_dir,
    load_or_build_templates,
    load_templates,
    save_templates,
    template_cache_key,
    template_cache_path,
)
from kspecpose.coarse.templates import (
    EdgeTemplates,
    TemplateSettings,
    build_templates,
    canonical_bins,
    deduplicate_bins,
    farthest_point_sampling,
    template_camera,
)

__all__ = [
    "CascadeResult",
    "CascadeSettings",
    "PoseVerifier",
    "TemplateCascade",
    "Verification",
    "VerifySettings",
    "VerifyView",
    "calibrate",
    "calibrated",
    "duel_scores",
    "edge_weight",
    "keep_better",
    "pose_nms",
    "rod_axis",
    "spin_angles",
    "spin_poses",
    "tilt_poses",
    "EdgeTemplates",
    "MatchSettings",
    "TemplateCacheError",
    "TemplateMatch",
    "TemplateMatcher",
    "TemplateSettings",
    "build_templates",
    "canonical_bins",
    "chamfer_scores",
    "default_cache_dir",
    "deduplicate_bins",
    "edge_orientation",
    "farthest_point_sampling",
    "image_edges",
    "load_or_build_templates",
    "load_templates",
    "oriented_distance_maps",
    "orientation_channel",
    "ray_rotation",
    "save_templates",
    "symmetric_rotation_error_deg",
    "template_camera",
    "template_cache_key",
    "template_cache_path",
    "within_one_bin",
]
