"""Per-stage samples, on-the-fly source, DataLoader workers, PoseDataModule and its Hydra configs."""

from __future__ import annotations


import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from kspecpose.data import (
    BopDataset,
    DetectionBatch,
    DetectionDataset,
    PhotometricAugment,
    PoseDataModule,
    RefineBatch,
    RefinePoseDataset,
    RoughBatch,
    RoughPoseDataset,
    SceneImage,
    SyntheticScenes,
    generate_dataset,
    perturb_pose,
    resolve_models,
    seeded_torch_rng,
)
from kspecpose.geometry import canonical_pose, crop_box_from_pose, project_points, symmetry_transforms
from kspecpose.render import Renderer

W, H, S = 128, 96, 48


def _angle_deg(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    tr = (R1.transpose(-1, -2) @ R2).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


@pytest.fixture(scope="module")
def models():
    return resolve_models(["pulley", "nut", "shaft"])


@pytest.fixture(scope="module")
def source(models):
    return SyntheticScenes(models, 4, seed=3, params={"width": W, "height": H})


def _fields(batch) -> dict:
    return {f: getattr(batch, f) for f in batch.__dataclass_fields__}


def test_perturb_pose_follows_the_ablation_protocol():
    n = 4000
    R = torch.eye(3).expand(n, 3, 3).double()
    t = torch.tensor([[0.0, 0.0, 1000.0]]).expand(n, 3).double()
    R0, t0 = perturb_pose(R, t, np.random.default_rng(0))
    ang = torch.deg2rad(_angle_deg(R0, R))
    assert ang.pow(2).mean().sqrt().item() == pytest.approx(0.3, rel=0.05)  # |N(0, 0.3)| about a random axis
    d = t0 - t
    assert d[:, 0].std().item() == pytest.approx(10.0, rel=0.06) and d[:, 1].std().item() == pytest.approx(10.0, rel=0.06)
    assert d[:, 2].std().item() == pytest.approx(80.0, rel=0.06)
    # Close to the camera the depth is clipped so the object stays in front of it.
    _, t1 = perturb_pose(R, torch.tensor([[0.0, 0.0, 100.0]]).expand(n, 3).double(), np.random.default_rng(1))
    assert float(t1[:, 2].min()) >= 50.0
    _, t2 = perturb_pose(R[:2], t[:2], np.random.default_rng(0), rot_sigma=0, xy_sigma=0, z_sigma=0)
    assert torch.equal(t2, t[:2])


def test_rough_samples_and_targets(source, models):
    ds = RoughPoseDataset(source, models, crop_size=S)
    b = RoughBatch.collate([ds[i] for i in range(len(ds))])
    B = len(ds)
    shapes = {"image": (B, 3, S, S), "K_crop": (B, 3, 3), "box": (B, 4), "K": (B, 3, 3), "R": (B, 3, 3), "t": (B, 3), "R_canon": (B, 3, 3),
              "t_canon": (B, 3), "vp": (B,), "ipr": (B,), "offset": (B, 2), "obj_id": (B,), "diameter": (B,)}
    for k, v in _fields(b).items():
        assert tuple(v.shape) == shapes[k], k
    assert b.vp.dtype == torch.long and b.ipr.dtype == torch.long and b.obj_id.dtype == torch.long and b.image.dtype == torch.float32
    assert len(b) == B and 0.0 <= float(b.image.min()) and float(b.image.max()) <= 1.0
    # Targets decode near the canonical rotation (within one viewpoint cell + half an in-plane bin).
    assert float(_angle_deg(ds.bins.decode(b.vp, b.ipr), b.R_canon).max()) < 25.0
    vp2, ipr2 = ds.bins.encode(ds.bins.decode(b.vp, b.ipr))
    assert torch.equal(vp2, b.vp) and torch.equal(ipr2, b.ipr)
    # The offset reproduces the projected centre, in the full image and in the crop.
    side = (b.box[:, 2:] - b.box[:, :2]).amax(1, keepdim=True)
    centre = project_points(b.t_canon[:, None], b.K)[:, 0]
    assert torch.allclose(0.5 * (b.box[:, :2] + b.box[:, 2:]) + b.offset * side, centre, atol=1e-3)
    assert torch.allclose(project_points(b.t_canon[:, None], b.K_crop)[:, 0], S / 2 - 0.5 + b.offset * S, atol=1e-3)
    for i in range(B):
        sym = models[int(b.obj_id[i])].symmetries
        Rc, tc = canonical_pose(b.R[i : i + 1], b.t[i : i + 1], sym)
        assert torch.allclose(Rc, b.R_canon[i : i + 1], atol=1e-5) and torch.allclose(tc, b.t_canon[i : i + 1], atol=1e-3)
        assert b.diameter[i].item() == pytest.approx(models[int(b.obj_id[i])].diameter)


class _PoseList(Dataset):
    """A hand-made source: the same image and box with the nut in symmetric poses."""

    def __init__(self, R: torch.Tensor, t: torch.Tensor):
        self.R, self.t = R, t
        self.image = torch.rand(3, H, W, generator=torch.Generator().manual_seed(0))

    def __len__(self):
        return len(self.R)

    def __getitem__(self, i):
        return SceneImage(
            image=self.image, K=torch.tensor([[150.0, 0, 63.5], [0, 150.0, 47.5], [0, 0, 1]]), obj_ids=torch.tensor([3]), R=self.R[i : i + 1].float(),
            t=self.t[i : i + 1].float(), bbox_obj=torch.tensor([[50.0, 40.0, 70.0, 60.0]]), bbox_visib=torch.tensor([[50.0, 40.0, 70.0, 60.0]]),
            visib_fract=torch.ones(1), px_count_visib=torch.tensor([400]),
        )


def test_symmetric_poses_share_rough_targets(models):
    nut = models[3]
    Rs, ts = symmetry_transforms(nut.symmetries, dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    q = torch.nn.functional.normalize(torch.randn(4, generator=g, dtype=torch.float64), dim=0)
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    R0 = quaternion_to_rotation_matrix(q[None])
    t0 = torch.tensor([[5.0, -3.0, 250.0]], dtype=torch.float64)
    R = R0 @ Rs  # every symmetric equivalent of one pose
    t = (R0 @ ts[..., None])[..., 0] + t0
    ds = RoughPoseDataset(_PoseList(R, t), {3: nut}, crop_size=32, jitter_shift=0.0, jitter_scale=0.0)
    b = RoughBatch.collate([ds[i] for i in range(len(ds))])
    assert len(b) == len(Rs) == 12
    assert (b.vp == b.vp[0]).all() and (b.ipr == b.ipr[0]).all()
    assert torch.allclose(b.offset, b.offset[:1].expand_as(b.offset), atol=1e-4)
    assert torch.allclose(b.R_canon, b.R_canon[:1].expand_as(b.R_canon), atol=1e-4)


def test_refine_samples(source, models):
    ds = RefinePoseDataset(source, models, crop_size=S)
    b = RefineBatch.collate([ds[i] for i in range(2)])
    assert b.image.shape == (2, 3, S, S) and len(b) == 2
    for k in ("edges_init", "mask_init", "mask_visib"):
        v = getattr(b, k)
        assert v.shape == (2, 1, S, S) and v.dtype == torch.float32 and float(v.min()) >= 0.0 and float(v.max()) <= 1.0, k
    assert set(b.mask_init.unique().tolist()) <= {0.0, 1.0} and set(b.mask_visib.unique().tolist()) <= {0.0, 1.0}
    assert b.mask_init.sum() > 0 and b.mask_visib.sum() > 0 and b.edges_init.sum() > 0
    assert b.flow.shape == (2, 2, S, S) and b.flow_valid.shape == (2, 1, S, S) and b.flow_valid.dtype == torch.bool
    assert (b.t_init[:, 2] >= 0.5 * b.t[:, 2] - 1e-4).all()
    assert torch.allclose(b.box, crop_box_from_pose(b.t_init, b.K, b.diameter, pad=1.5))
    r = Renderer(S, S, backend="gl")
    init = r.render(models, b.obj_id, b.R_init, b.t_init, b.K_crop)
    gt = r.render(models, b.obj_id, b.R, b.t, b.K_crop, edges=False)
    assert torch.equal(init.mask.float(), b.mask_init) and torch.allclose(init.edges, b.edges_init)
    # Valid flow moves init-render pixels onto the GT silhouette.
    ys, xs = torch.meshgrid(torch.arange(S), torch.arange(S), indexing="ij")
    for i in range(2):
        v = b.flow_valid[i, 0]
        assert bool((v <= b.mask_init[i, 0].bool()).all())
        assert int(v.sum()) >= 100, i  # both seeded samples keep 500+ valid pixels, so the check below has data
        u2 = (xs + b.flow[i, 0]).round().long()[v].clamp(0, S - 1)
        v2 = (ys + b.flow[i, 1]).round().long()[v].clamp(0, S - 1)
        assert gt.mask[i, 0][v2, u2].float().mean() > 0.9


def test_refine_samples_with_observed_crops(source, models):
    # Far starts put the part (partly) outside a crop around the start; an observed crop takes in its visible box.
    far = dict(rot_sigma=0.3, xy_sigma=40.0, z_sigma=20.0)
    pose = RefinePoseDataset(source, models, crop_size=S, **far)
    seen = RefinePoseDataset(source, models, crop_size=S, crop_box="observed", box_shift=0.0, box_scale=0.0, **far)

    def area(b):  # visible-mask area in the full image's pixels
        return float(b.mask_visib.sum()) * float((b.box[0, 2] - b.box[0, 0]) / S) ** 2

    lost = 0.0
    for i in range(4):
        a, b = pose[i], seen[i]
        torch.testing.assert_close(a.t_init, b.t_init)  # the same start: only the crop differs
        own = crop_box_from_pose(b.t_init, b.K, b.diameter, pad=1.0)
        assert (b.box[:, :2] <= own[:, :2] + 1e-3).all() and (b.box[:, 2:] >= own[:, 2:] - 1e-3).all()
        assert area(b) > 0 and area(b) >= 0.9 * area(a), i
        lost += area(b) - area(a)
    assert lost > 0  # some start's own crop cut its part
    with pytest.raises(Exception, match="crop_box"):
        RefinePoseDataset(source, models, crop_size=S, crop_box="detector")


def test_detection_samples(source, models):
    ds = DetectionDataset(source, models)
    b = DetectionBatch.collate([ds[0], ds[1]])
    assert len(b.images) == 2 and b.images[0].shape == (3, H, W)
    for tgt in b.targets:
        boxes, labels = tgt["boxes"], tgt["labels"]
        assert boxes.dtype == torch.float32 and labels.dtype == torch.long and len(boxes) == len(labels) >= 1
        assert set(labels.tolist()) <= set(models)
        assert (boxes[:, 2] > boxes[:, 0]).all() and (boxes[:, 0] >= -0.5).all() and (boxes[:, 2] <= W - 0.5).all()
    moved = b.to("cpu")
    assert isinstance(moved, DetectionBatch) and torch.equal(moved.images[1], b.images[1])


def test_dataloader_workers_give_the_same_batches(source, models):
    ds = RoughPoseDataset(source, models, crop_size=32, augment=PhotometricAugment())
    serial = list(DataLoader(ds, batch_size=2, num_workers=0, collate_fn=RoughBatch.collate))
    parallel = list(DataLoader(ds, batch_size=2, num_workers=2, collate_fn=RoughBatch.collate))
    assert len(serial) == len(parallel) == 2
    for a, b in zip(serial, parallel):
        for k, v in _fields(a).items():
            assert torch.equal(v, getattr(b, k)), k


def test_augment_is_seeded_and_keeps_range():
    aug = PhotometricAugment(noise_p=1.0, blur_p=1.0, exposure_p=1.0)
    x = torch.rand(2, 3, 16, 16)
    with seeded_torch_rng(7):
        a = aug(x)
    with seeded_torch_rng(7):
        b = aug(x)
    assert torch.equal(a, b) and not torch.equal(a, x) and float(a.min()) >= 0 and float(a.max()) <= 1
    off = PhotometricAugment(exposure_p=0, color_p=0, blur_p=0, motion_blur_p=0, noise_p=0)
    assert torch.equal(off(x), x)
    with pytest.raises(Exception, match="probability"):
        PhotometricAugment(noise_p=2.0)


def test_datamodule_synthetic_stages():
    common = dict(objects=["nut", "pulley"], image_size=(H, W), crop_size=32, num_train=2, num_val=2, num_test=1, batch_size=2)
    dm = PoseDataModule("refine_pretrain", **common)
    assert sorted(dm.models) == [1, 3]
    b = next(iter(dm.train_dataloader()))
    assert isinstance(b, RefineBatch) and b.image.shape == (2, 3, 32, 32)
    dm = PoseDataModule("detect", **common)
    assert isinstance(next(iter(dm.val_dataloader())), DetectionBatch)
    with pytest.raises(ValueError, match="stage must be one of"):
        PoseDataModule("pose", **common)
    with pytest.raises(ValueError, match="needs root"):
        PoseDataModule("rough", source="bop")


def test_datamodule_from_bop_folder(tmp_path):
    generate_dataset(tmp_path, ["pulley", "nut"], num_scenes=2, images_per_scene=1, params={"width": W, "height": H}, progress=False)
    # The on-the-fly source renders the same scenes as the generator (image 0 of each scene).
    disk, live = BopDataset(tmp_path, "train")[1], SyntheticScenes(resolve_models(["pulley", "nut"]), 2, seed=0, params={"width": W, "height": H})[1]
    assert torch.equal(disk.obj_ids, live.obj_ids) and torch.allclose(disk.R, live.R) and torch.allclose(disk.t, live.t)
    assert torch.allclose(disk.bbox_visib, live.bbox_visib) and torch.allclose(disk.visib_fract, live.visib_fract)
    dm = PoseDataModule("rough", source="bop", root=str(tmp_path), objects=["nut", "pulley"], crop_size=32, num_val=1, batch_size=8)
    assert sorted(dm.models) == [1, 3] and dm.models[3].symmetries
    dm.setup()
    n_tr, n_val = len(dm.datasets["train"]), len(dm.datasets["val"])
    assert n_tr >= 1 and n_val >= 1
    b = next(iter(dm.train_dataloader()))
    assert isinstance(b, RoughBatch) and len(b) == min(n_tr, 8)
    dm = PoseDataModule("refine", source="bop", root=str(tmp_path), objects=[3], crop_size=32, num_val=1, batch_size=2)
    b = next(iter(dm.train_dataloader()))
    assert isinstance(b, RefineBatch) and (b.obj_id == 3).all() and b.mask_visib.sum() > 0
    # The refiner's source reads only the sampled instance's mask; the samples equal those of a source with every mask.
    dm.setup()
    ds = dm.datasets["train"].dataset
    assert not ds.source.load_masks and ds.augment is None
    lean = [ds[i] for i in range(len(ds))]
    ds.source.load_masks = True
    for a, full in zip(lean, [ds[i] for i in range(len(ds))]):
        assert torch.equal(a.mask_visib, full.mask_visib) and torch.equal(a.image, full.image)
    # Training crops are augmented per batch after the transfer, validation crops are not.
    trainer = type("T", (), {"training": True})()
    dm.trainer = trainer
    x = b.image.clone()
    torch.manual_seed(0)
    assert not torch.equal(dm.on_after_batch_transfer(b, 0).image, x)
    trainer.training = False
    assert torch.equal(dm.on_after_batch_transfer(b, 0).image, b.image)
    ds.source.load_masks = False
    # Precomputed: every training sample once per variant, the first variant equal to the live samples.
    from kspecpose.data.precomputed import PrecomputedSamples

    pre = PoseDataModule("refine", source="bop", root=str(tmp_path), objects=[3], crop_size=32, num_val=1, batch_size=2, precompute_variants=2)
    pre.setup()
    cached, train = pre.datasets["train"], dm.datasets["train"]
    lean = [train[i] for i in range(len(train))]
    assert isinstance(cached, PrecomputedSamples) and len(cached) == 2 * len(lean)
    for i, live in enumerate(lean):
        c = cached[i]
        assert torch.equal(c.mask_visib, live.mask_visib) and torch.allclose(c.image, live.image, atol=1e-3)
        assert c.image.dtype == torch.float32 and torch.equal(c.R_init, live.R_init)
    assert not torch.equal(cached[len(lean)].R_init, lean[0].R_init)  # another start
    assert isinstance(next(iter(pre.train_dataloader())), RefineBatch)
    with pytest.raises(ValueError, match="precompute_variants"):
        PoseDataModule("refine", source="bop", root=str(tmp_path), objects=[3], precompute_variants=-1)
    with pytest.raises(ValueError, match="'housing' is not a model"):
        PoseDataModule("rough", source="bop", root=str(tmp_path), objects=["housing"])
    with pytest.raises(ValueError, match="obj_id 2"):
        PoseDataModule("rough", source="bop", root=str(tmp_path), objects=[2])


def test_hydra_data_configs(tmp_path):
    import hydra
    from kspecpose.training import compose_config

    cfg = compose_config(["data.num_workers=0", "data.image_size=[96,128]", "data.crop_size=32", "data.num_train=2", "data.num_val=1", "data.objects=[nut]"])
    dm = hydra.utils.instantiate(cfg.data)
    assert isinstance(dm, PoseDataModule) and dm.stage == cfg.stage_name and sorted(dm.models) == [3]
    assert dm.noise["rot_sigma"] == 0.3 and dm.noise["xy_sigma"] == 10.0 and dm.noise["z_sigma"] == 80.0
    cfg = compose_config(["data=bop"])
    with pytest.raises(Exception, match=r"data\.root"):
        hydra.utils.instantiate(cfg.data)


def test_cli_help_and_errors(capsys, tmp_path):
    from kspecpose.cli.generate import main

    assert main(["--help"]) == 0
    assert "output_dir" in capsys.readouterr().out
    assert main([f"output_dir={tmp_path}", "num_scenes=1", "objects=[gear]", "progress=false"]) == 2
    assert "unknown builtin object 'gear'" in capsys.readouterr().err
    assert main(["no_such_key=1"]) == 2


def test_precomputed_samples_errors_and_reseeding(source, models):
    from kspecpose.data.precomputed import PrecomputedSamples, reseeded

    ds = RefinePoseDataset(source, models, crop_size=16, render_backend="torch")
    other = reseeded(torch.utils.data.Subset(ds, [0, 1]), 5)
    assert other.dataset.seed == ds.seed + 5 and other.indices == [0, 1] and ds.seed == 0
    with pytest.raises(Exception, match="variants must be >= 1"):
        PrecomputedSamples(ds, RefineBatch.collate, variants=0)
    with pytest.raises(Exception, match="empty"):
        PrecomputedSamples(torch.utils.data.Subset(ds, []), RefineBatch.collate)
    with pytest.raises(Exception, match="no seed"):
        reseeded(torch.utils.data.TensorDataset(torch.zeros(2)), 1)
    cached = PrecomputedSamples(torch.utils.data.Subset(ds, [0]), RefineBatch.collate, progress=False)
    with pytest.raises(IndexError, match="out of range"):
        cached[1]
