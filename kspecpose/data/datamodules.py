"""``PoseDataModule``: one Lightning data module for every stage, from on-the-fly renders or a BOP folder."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from kspecpose.data.augment import PhotometricAugment
from kspecpose.data.bop import BopDataset, find_models_dir, load_bop_models, resolve_obj_ids
from kspecpose.data.init_poses import InitMixture, load_init_errors
from kspecpose.data.precomputed import PrecomputedSamples
from kspecpose.data.samples import DetectionBatch, DetectionDataset, RefineBatch, RefinePoseDataset, RoughBatch, RoughPoseDataset
from kspecpose.data.scene_render import SyntheticScenes
from kspecpose.data.scenes import SceneParams, resolve_models

log = logging.getLogger(__name__)

# identify (the box classifier) and box_refine (the box refiner) train on the detector's batches: images and labelled boxes.
STAGES = {"detect": "detect", "detection": "detect", "identify": "detect", "box_refine": "detect", "rough": "rough", "refine": "refine", "refine_pretrain": "refine"}
_VAL_SEED_OFFSET = 1_000_003
_TEST_SEED_OFFSET = 2_000_003


# Stages whose training crops are augmented per batch in on_after_batch_transfer rather than per sample.
BATCH_AUGMENTED = ("rough", "refine")


# At most this share of a training split's samples is held out for validation, so that a small dataset keeps most
# of its images for training.
MAX_HOLDOUT_SHARE = 0.2


def _holdout(ds: Dataset, n_val: int) -> tuple[list[int], list[int]]:
    """Split a stage dataset into train/val indices at an image boundary (about ``n_val`` val samples).

    Crops of one image never land on both sides, so validation sees unseen images. On a small split the hold-out is
    capped at :data:`MAX_HOLDOUT_SHARE` of the samples (with a warning), and both sides keep at least one image.

    Example:
        >>> class Crops:  # 10 images of 4 crops each
        ...     index = [(i // 4, i % 4) for i in range(40)]
        >>> train, val = _holdout(Crops(), 200)   # more than the split holds: 8 of 40 held out, 2 images
        >>> len(train), len(val)
        (32, 8)
    """
    index = getattr(ds, "index", None)
    items = [i for i, _ in index] if index is not None else list(range(len(ds)))  # type: ignore[arg-type]
    n = len(items)
    images = sorted(set(items))
    if n_val <= 0 or len(images) < 2:
        return list(range(n)), []
    want = min(int(n_val), max(1, int(MAX_HOLDOUT_SHARE * n)))
    if want < n_val:
        log.warning("num_val=%d is more than %d %% of the training split's %d samples (%d images): %d held out for "
                    "validation instead", n_val, round(100 * MAX_HOLDOUT_SHARE), n, len(images), want)
    cut_item = max(items[n - want], images[1])  # at least one image trains
    train = [k for k, i in enumerate(items) if i < cut_item]
    val = [k for k, i in enumerate(items) if i >= cut_item]
    return train, val


class PoseDataModule(pl.LightningDataModule):
    """Data for one stage (``'detect'``, ``'rough'``, ``'refine'``), rendered on the fly or read from disk.

    ``source='synthetic'`` renders a new scene per item (seeded by ``(seed, index)``, so
    the data are the same for any number of workers); ``source='bop'`` reads a BOP
    folder (ours, T-LESS, ITODD). :attr:`models` is ready right after construction.

    Args:
        stage: ``'detect'``, ``'rough'``, ``'refine'`` (``'refine_pretrain'`` = refine; ``'identify'``, the box
            classifier, and ``'box_refine'``, the box refiner, = detect).
        source: ``'synthetic'`` or ``'bop'``.
        root: BOP dataset folder (``source='bop'``).
        objects: part names or obj_ids (``None`` = all built-in parts / all models of the BOP set); with
            ``source='bop'`` names are the dataset's own (:func:`~kspecpose.data.bop.resolve_obj_ids`).
        train_split, val_split, test_split: BOP split folders; with ``val_split=None``,
            ``num_val`` items are held out of the training split.
        crop_size: crop side ``S`` (rough and refine).
        batch_size, num_workers, pin_memory: DataLoader settings.
        num_train, num_val, num_test: dataset sizes (synthetic), or caps (BOP; ``None`` = all).
        image_size: ``(height, width)`` of synthetic images (BOP images keep their size).
        scene: extra :class:`~kspecpose.data.scenes.SceneParams` fields for synthetic scenes.
        rot_sigma, xy_sigma, z_sigma, min_depth_ratio, max_depth_ratio: refine init-pose noise
            (std in rad and mm; the paper's ablation protocol by default).
        min_visib_fract: instances less visible than this are not used (rough, refine).
        detect_min_visib_fract: the same for detection targets.
        detect_images: detection training images: ``'render'`` (the source's own: full scene renders or the
            BOP images) or ``'composite'`` (:class:`~kspecpose.data.composite.CompositeDetectionDataset`: sprites of
            the models pasted on backgrounds, about 10x cheaper per image; ``num_train`` of them, or as many as the
            source's train images).
            Validation and test images are the source's own either way.
        detect_class_agnostic: label every part 1 ("part") for a class-agnostic detector
            (``model.net.num_classes=2``, ``model.class_agnostic=true``); the pipeline then identifies each box
            by template verification.
        composite: :class:`~kspecpose.data.composite.CompositeParams` fields; sprites:
            :class:`~kspecpose.data.sprites.SpriteSettings` fields, plus ``cache_dir``.
        augment: photometric augmentation of training samples (rough and refine crops: per batch, after the
            transfer to the device, so a precomputed sample is augmented afresh every epoch).
        augment_params: keyword arguments of :class:`~kspecpose.data.augment.PhotometricAugment`.
        n_viewpoints, n_inplane: rough-stage bins.
        rough_crop_pad, refine_crop_pad: crop paddings; jitter_shift, jitter_scale: rough box jitter.
        refine_crop_box: the refiner's crop, ``'pose'`` (around the start alone) or ``'observed'`` (grown to take in
            the part's jittered visible box; :class:`~kspecpose.data.RefinePoseDataset`).
        init_mixture: weights of the refiner's training starts (``paper``, ``measured``, ``small`` and the
            ``small_*`` sigmas of :class:`~kspecpose.data.init_poses.InitMixture`); ``None`` = the paper's noise
            alone. Validation and test always use the paper's noise, so their figures stay comparable.
        init_errors: a :class:`~kspecpose.data.init_poses.PoseErrorSamples` JSON file for ``measured``, or
            ``'template'`` for the shipped measurement of the training-free path (``kspecpose/data/init_errors/``).
        render_backend: ``'gl'`` or ``'torch'``.
        seed: base seed (val and test use fixed offsets of it).
        precompute_variants: 0 computes training samples as the loader asks for them; ``k >= 1`` computes
            ``k`` differently seeded copies of every rough or refine training sample of a BOP source once, at setup, and
            holds them in memory (:class:`~kspecpose.data.precomputed.PrecomputedSamples`), so training
            steps no longer wait for the loader (about 140 kB per 96 px refiner sample).

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> m = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=7)
        >>> dm = PoseDataModule("rough", objects={7: m}, num_train=4, num_val=2)
        >>> sorted(dm.models)
        [7]
    """

    def __init__(
        self,
        stage: str = "rough",
        source: str = "synthetic",
        root: str | None = None,
        objects: Sequence[str | int] | Mapping[int, Any] | None = None,
        train_split: str = "train",
        val_split: str | None = None,
        test_split: str | None = None,
        crop_size: int = 240,
        batch_size: int = 16,
        num_workers: int = 0,
        pin_memory: bool = False,
        num_train: int | None = 1000,
        num_val: int | None = 100,
        num_test: int | None = 100,
        image_size: Sequence[int] = (480, 640),
        scene: Mapping[str, Any] | None = None,
        rot_sigma: float = 0.3,
        xy_sigma: float = 10.0,
        z_sigma: float = 80.0,
        min_depth_ratio: float = 0.5,
        max_depth_ratio: float | None = None,
        min_visib_fract: float = 0.3,
        detect_min_visib_fract: float = 0.1,
        detect_images: str = "render",
        detect_class_agnostic: bool = False,
        composite: Mapping[str, Any] | None = None,
        sprites: Mapping[str, Any] | None = None,
        augment: bool = True,
        augment_params: Mapping[str, Any] | None = None,
        n_viewpoints: int = 64,
        n_inplane: int = 60,
        rough_crop_pad: float = 1.2,
        refine_crop_pad: float = 1.5,
        refine_crop_box: str = "pose",
        jitter_shift: float = 0.1,
        jitter_scale: float = 0.15,
        init_mixture: Mapping[str, float] | None = None,
        init_errors: str | None = None,
        render_backend: str = "gl",
        seed: int = 0,
        precompute_variants: int = 0,
    ) -> None:
        super().__init__()
        if stage not in STAGES:
            raise ValueError(f"PoseDataModule: stage must be one of {sorted(STAGES)}, got {stage!r}")
        if source not in ("synthetic", "bop"):
            raise ValueError(f"PoseDataModule: source must be 'synthetic' or 'bop', got {source!r}")
        if source == "bop" and not root:
            raise ValueError("PoseDataModule: source='bop' needs root=<BOP dataset folder> (e.g. data.root=/path/to/dataset)")
        size = [int(image_size)] * 2 if isinstance(image_size, int) else [int(x) for x in image_size]
        if len(size) != 2:
            raise ValueError(f"PoseDataModule: image_size must be (height, width), got {image_size!r}")
        self.stage = STAGES[stage]
        self.source = source
        self.root = Path(root) if root else None
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.crop_size = int(crop_size)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.pin_memory = bool(pin_memory)
        self.sizes = {"train": num_train, "val": num_val, "test": num_test}
        self.scene_params = SceneParams(height=size[0], width=size[1], **dict(scene or {}))
        self.noise = dict(rot_sigma=rot_sigma, xy_sigma=xy_sigma, z_sigma=z_sigma, min_depth_ratio=min_depth_ratio, max_depth_ratio=max_depth_ratio)
        self.min_visib_fract = float(min_visib_fract)
        self.detect_min_visib_fract = float(detect_min_visib_fract)
        if detect_images not in ("render", "composite"):
            raise ValueError(f"PoseDataModule: detect_images must be 'render' or 'composite', got {detect_images!r}")
        self.detect_images = detect_images
        self.detect_class_agnostic = bool(detect_class_agnostic)
        self.composite_params = dict(composite or {})
        self.sprite_settings = dict(sprites or {})
        self.augment = bool(augment)
        self.augment_params = dict(augment_params or {})
        self.bins = (int(n_viewpoints), int(n_inplane))
        self.rough_crop_pad, self.refine_crop_pad = float(rough_crop_pad), float(refine_crop_pad)
        self.refine_crop_box = str(refine_crop_box)
        self.jitter = (float(jitter_shift), float(jitter_scale))
        self.init_mixture = InitMixture(**dict(init_mixture)) if init_mixture else None
        self.init_errors = load_init_errors(init_errors) if init_errors else None
        if self.init_mixture is not None and self.init_mixture.measured > 0 and self.init_errors is None:
            raise ValueError("PoseDataModule: init_mixture.measured > 0 needs init_errors=<PoseErrorSamples JSON> or init_errors=template")
        self.render_backend = render_backend
        self.seed = int(seed)
        if source == "synthetic":
            self.models: dict[int, Any] = resolve_models(objects)
        else:
            assert self.root is not None
            mdir = find_models_dir(self.root)
            names = None if objects is None or isinstance(objects, Mapping) else [objects] if isinstance(objects, (str, int)) else objects
            self.models = load_bop_models(mdir, None if names is None else resolve_obj_ids(names, mdir))
        self.datasets: dict[str, Dataset] = {}
        self._batch_augment: PhotometricAugment | None = None
        if int(precompute_variants) < 0:
            raise ValueError(f"PoseDataModule: precompute_variants must be >= 0, got {precompute_variants}")
        self.precompute_variants = int(precompute_variants)

    # ------------------------------------------------------------------ datasets
    def _scene_source(self, split: str) -> Dataset:
        offset = {"train": 0, "val": _VAL_SEED_OFFSET, "test": _TEST_SEED_OFFSET}[split]
        if self.source == "synthetic":
            n = self.sizes[split]
            if not n:
                raise ValueError(f"PoseDataModule: num_{split} must be >= 1 for the synthetic source")
            return SyntheticScenes(self.models, int(n), seed=self.seed + offset, params=self.scene_params, backend=self.render_backend)
        name = self.splits[split] or self.splits["train"]
        # The refiner reads only its sampled instance's visible mask (BopDataset.read_instance_mask), not every mask.
        ds = BopDataset(self.root, name, obj_ids=sorted(self.models))  # type: ignore[arg-type]
        ds.check_ground_truth()
        return ds

    def _stage_dataset(self, source: Dataset, split: str) -> Dataset:
        train = split == "train"
        # Rough and refine crops are augmented per batch after the transfer (on_after_batch_transfer): one kornia call
        # for the batch instead of one per sample, which was a quarter of a refiner sample's loading time.
        per_sample = self.augment and train and self.stage not in BATCH_AUGMENTED
        aug = PhotometricAugment(**self.augment_params) if per_sample else None
        seed = self.seed + {"train": 0, "val": _VAL_SEED_OFFSET, "test": _TEST_SEED_OFFSET}[split]
        if self.stage == "detect":
            return DetectionDataset(
                source, self.models, min_visib_fract=self.detect_min_visib_fract, augment=aug, seed=seed, class_agnostic=self.detect_class_agnostic
            )
        if self.stage == "rough":
            return RoughPoseDataset(
                source,
                self.models,
                crop_size=self.crop_size,
                n_viewpoints=self.bins[0],
                n_inplane=self.bins[1],
                crop_pad=self.rough_crop_pad,
                jitter_shift=self.jitter[0] if train else 0.0,
                jitter_scale=self.jitter[1] if train else 0.0,
                min_visib_fract=self.min_visib_fract,
                augment=aug,
                seed=seed,
            )
        return RefinePoseDataset(
            source,
            self.models,
            crop_size=self.crop_size,
            crop_pad=self.refine_crop_pad,
            crop_box=self.refine_crop_box,
            min_visib_fract=self.min_visib_fract,
            augment=aug,
            seed=seed,
            render_backend=self.render_backend,
            init_mixture=self.init_mixture if train else None,
            init_errors=self.init_errors if train else None,
            **self.noise,
        )

    def _cap(self, ds: Dataset, n: int | None, start: int = 0) -> Dataset:
        total = len(ds)  # type: ignore[arg-type]
        if n is None or self.source == "synthetic" or start + n >= total:
            return Subset(ds, range(start, total)) if start else ds
        return Subset(ds, range(start, start + int(n)))

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        if self.source == "bop" and self.splits["val"] is None:
            full = self._stage_dataset(self._scene_source("train"), "train")
            val_full = self._stage_dataset(self._scene_source("train"), "val")
            train_idx, val_idx = _holdout(full, int(self.sizes["val"] or 0))
            self.datasets["train"] = self._cap(Subset(full, train_idx), self.sizes["train"])
            self.datasets["val"] = Subset(val_full, val_idx)
        else:
            for split in ("train", "val"):
                self.datasets[split] = self._cap(self._stage_dataset(self._scene_source(split), split), self.sizes[split])
        if self.source == "synthetic" or self.splits["test"] is not None:
            self.datasets["test"] = self._cap(self._stage_dataset(self._scene_source("test"), "test"), self.sizes["test"])
        if self.stage == "detect" and self.detect_images == "composite":
            self.datasets["train"] = self._composite_train()
        if self.precompute_variants and self.stage in BATCH_AUGMENTED and self.source == "synthetic":
            log.warning(
                "PoseDataModule: precompute_variants=%d is ignored for the synthetic source (each of its samples renders "
                "a whole scene); generate a split with `kspecpose generate` and use data=bop to precompute",
                self.precompute_variants,
            )
        elif self.precompute_variants and self.stage in BATCH_AUGMENTED:
            self.datasets["train"] = PrecomputedSamples(
                self.datasets["train"], self.collate_fn, variants=self.precompute_variants, num_workers=self.num_workers
            )

    def _composite_train(self) -> Dataset:
        from kspecpose.data.composite import CompositeDetectionDataset
        from kspecpose.data.sprites import SpriteBank

        st = dict(self.sprite_settings)
        cache_dir = st.pop("cache_dir", None)
        bank = SpriteBank(self.models, st, cache_dir=cache_dir)
        h, w = self.scene_params.height, self.scene_params.width
        if self.source == "bop":  # composites at the size of the dataset's own images
            first = self.datasets["val"][0] if len(self.datasets.get("val", [])) else None
            if first is not None:
                h, w = first.images[0].shape[-2:]
        return CompositeDetectionDataset(
            # As many composites per epoch as the source had images, so epochs (and schedules) keep their length.
            bank, int(self.sizes["train"] or len(self.datasets["train"]) or 20000), (int(h), int(w)), seed=self.seed, params=self.composite_params,
            min_visib_fract=self.detect_min_visib_fract, class_agnostic=self.detect_class_agnostic,
        )

    @property
    def collate_fn(self) -> Any:
        return {"detect": DetectionBatch.collate, "rough": RoughBatch.collate, "refine": RefineBatch.collate}[self.stage]

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        self.setup()
        if split not in self.datasets:
            raise ValueError(f"PoseDataModule: no {split} data (set {split}_split for a BOP source)")
        # Precomputed samples are slices of tensors in memory: worker processes would only add copies.
        workers = 0 if isinstance(self.datasets[split], PrecomputedSamples) else self.num_workers
        return DataLoader(
            self.datasets[split],
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=workers,
            collate_fn=self.collate_fn,
            pin_memory=self.pin_memory,
            persistent_workers=workers > 0,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """Photometric augmentation of training crops, per batch on the batch's device (rough and refine stages)."""
        trainer = getattr(self, "trainer", None)
        if self.stage not in BATCH_AUGMENTED or not self.augment or trainer is None or not trainer.training:
            return batch
        if self._batch_augment is None:
            self._batch_augment = PhotometricAugment(**self.augment_params)
        batch.image = self._batch_augment(batch.image)
        return batch

    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        if hasattr(batch, "to") and hasattr(batch, "__dataclass_fields__"):
            return batch.to(device)
        return super().transfer_batch_to_device(batch, device, dataloader_idx)
