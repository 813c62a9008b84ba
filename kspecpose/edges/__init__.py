"""Edge maps: image edges (kornia Canny), edge orientations, orientation-split distance transforms and their
differentiable lookups. One home for what the template matcher, the edge-alignment refiner and the pose
verifier all read images through.

Convention:
    Pixel centres at integer coordinates, ``u`` right, ``v`` down; orientations are line normals modulo pi.
"""

from kspecpose.edges.blur import (
    MAX_BLUR_GAIN,
    MIN_BLUR_GAIN,
    blur_gain,
    deblur_round,
    deconvolve_gaussian,
    estimate_blur,
    estimate_blur_covariance,
)
from kspecpose.edges.maps import (
    MAX_EXPOSURE_GAIN,
    binary_dilation,
    edge_orientation,
    exposure_gain,
    image_edges,
    orientation_channel,
    oriented_distance_at,
    oriented_distance_maps,
    sample_binned,
    sample_binned_grad,
    sample_map,
    subpixel_edge_offsets,
)

__all__ = ["MAX_BLUR_GAIN", "MAX_EXPOSURE_GAIN", "MIN_BLUR_GAIN", "binary_dilation", "blur_gain", "deblur_round", "deconvolve_gaussian", "edge_orientation", "estimate_blur", "estimate_blur_covariance", "exposure_gain", "image_edges", "orientation_channel", "oriented_distance_at", "oriented_distance_maps", "sample_binned", "sample_binned_grad", "sample_map", "subpixel_edge_offsets"]
