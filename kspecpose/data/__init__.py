"""Data: BOP format I/O, the synthetic scene generator, per-stage samples and the Lightning data module.

- :mod:`~kspecpose.data.bop`: validated BOP JSON/image I/O and :class:`BopDataset` (any BOP split).
- :mod:`~kspecpose.data.scenes`: synthetic table-top scenes; :mod:`~kspecpose.data.scene_render`: their rendering
  and the on-the-fly :class:`SyntheticScenes` source.
- :mod:`~kspecpose.data.generate`: :func:`generate_dataset`, writing scenes in the BOP format (resumable), and
  :func:`generated_working_range`, the depths a generated split's camera sees its parts at.
- :mod:`~kspecpose.data.batches`: :class:`RoughBatch`, :class:`RefineBatch`, :class:`DetectionBatch`;
  :mod:`~kspecpose.data.samples`: their datasets.
- :mod:`~kspecpose.data.init_poses`: :class:`InitMixture` and :class:`PoseErrorSamples`, the refiner's training starts.
- :mod:`~kspecpose.data.augment`: photometric augmentation through kornia.
- :mod:`~kspecpose.data.precomputed`: :class:`PrecomputedSamples`, a stage's training samples computed once.
- :mod:`~kspecpose.data.datamodules`: :class:`PoseDataModule`.

Nothing renders or touches a GL context at import time.
"""

from kspecpose.data.augment import PhotometricAugment, seeded_torch_rng
from kspecpose.data.bop import BopDataset, BopFormatError, SceneImage, load_bop_models
from kspecpose.data.composite import CompositeDetectionDataset, CompositeParams
from kspecpose.data.datamodules import PoseDataModule
from kspecpose.data.generate import GenerateResult, generate_dataset, generated_working_range
from kspecpose.data.init_poses import InitMixture, PoseErrorSamples
from kspecpose.data.precomputed import PrecomputedSamples
from kspecpose.data.samples import (
    DetectionBatch,
    DetectionDataset,
    RefineBatch,
    RefinePoseDataset,
    RoughBatch,
    RoughPoseDataset,
    perturb_pose,
)
from kspecpose.data.scene_render import SceneRenderer, SyntheticScenes
from kspecpose.data.scenes import SceneParams, resolve_models
from kspecpose.data.sprites import SpriteBank, SpriteSettings

__all__ = [
    "BopDataset",
    "BopFormatError",
    "CompositeDetectionDataset",
    "CompositeParams",
    "DetectionBatch",
    "DetectionDataset",
    "GenerateResult",
    "InitMixture",
    "PhotometricAugment",
    "PoseDataModule",
    "PoseErrorSamples",
    "PrecomputedSamples",
    "RefineBatch",
    "RefinePoseDataset",
    "RoughBatch",
    "RoughPoseDataset",
    "SceneImage",
    "SceneParams",
    "SceneRenderer",
    "SpriteBank",
    "SpriteSettings",
    "SyntheticScenes",
    "generate_dataset",
    "generated_working_range",
    "load_bop_models",
    "perturb_pose",
    "resolve_models",
    "seeded_torch_rng",
]
