"""Data throughput: synthetic images generated per second (1 vs 2 worker processes), optical-flow ground truth
pairs per second, and DataLoader samples/s against the real training step's samples/s (is the loader the
bottleneck?). Loader and step are the shipped ones: built from the Hydra configs of ``experiment=paper`` (full)
or ``experiment=cpu_quick`` (``--quick``), the step is the LightningModule's ``compute_loss`` + backward +
optimizer step on a loader batch (the refiner's phase 2 unrolls ``n_iter_train`` iterations with in-loop rendering).

    python benchmarks/data.py            # full: 640x480 images, experiment=paper (240 crops)
    python benchmarks/data.py --quick    # fewer images, experiment=cpu_quick (96 crops)

Prints its figures and the machine they were measured on.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from configs import optimizer_of, stage_config, stage_module  # noqa: E402
from machine import default_device, machine_info, wall_times  # noqa: E402


def bench_generate(root: Path, scenes: int, images: int, workers: int, width: int, height: int) -> float:
    from kspecpose.data.generate import generate_dataset

    out = root / f"gen_w{workers}"
    res = generate_dataset(out, objects=None, num_scenes=scenes, images_per_scene=images, split="train", seed=0,
                           params={"width": width, "height": height}, num_workers=workers, progress=False)
    return res.images / res.seconds


def bench_flow(pairs: int, size: int, device: torch.device) -> float:
    from kspecpose.objects import builtin
    from kspecpose.render import Renderer, optical_flow

    model = builtin("pulley")
    K = torch.tensor([[size * 2.0, 0, size / 2 - 0.5], [0, size * 2.0, size / 2 - 0.5], [0, 0, 1.0]], device=device)[None].expand(pairs, 3, 3)
    R = torch.eye(3, device=device).expand(pairs, 3, 3).contiguous()
    t = torch.tensor([[0.0, 0.0, 80.0]], device=device).expand(pairs, 3).contiguous()
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    R2 = axis_angle_to_rotation_matrix(torch.full((pairs, 3), 0.05, device=device)) @ R
    t2 = t + torch.tensor([1.0, -1.0, 3.0], device=device)
    r = Renderer(size, size, backend="torch")
    d_src = r.render({1: model}, [1] * pairs, R, t, K, edges=False).depth
    d_tgt = r.render({1: model}, [1] * pairs, R2, t2, K, edges=False).depth
    optical_flow(d_src, R, t, R2, t2, K, depth_tgt=d_tgt)
    n = 0
    start = time.perf_counter()
    while time.perf_counter() - start < 1.0:
        optical_flow(d_src, R, t, R2, t2, K, depth_tgt=d_tgt)
        n += pairs
    return n / (time.perf_counter() - start)


def loader(root: Path, stage: str, experiment: str, workers: int, batch_size: int | None = None):
    """(training DataLoader, its PoseDataModule) as the experiment's config builds them, on the BOP data under
    ``root`` (``batch_size``: instead of the config's)."""
    import hydra

    cfg = stage_config(stage, experiment)
    extra = {} if batch_size is None else {"batch_size": batch_size}
    dm = hydra.utils.instantiate(cfg.data, source="bop", root=str(root), num_workers=workers, num_train=None, num_val=2, **extra)
    dm.setup("fit")
    return dm.train_dataloader(), dm


LOADER_BATCH = 4


def bench_loader(root: Path, stage: str, experiment: str, workers: int, batches: int) -> float:
    """Samples/s the training loader delivers (its first batch, which starts the workers, not counted). Batches
    of LOADER_BATCH: the few benchmark images give several batches per epoch, so that both workers stay busy
    (a loader's samples/s hardly depends on its batch size; the step's does, so it keeps the config's)."""
    dl, _ = loader(root, stage, experiment, workers, LOADER_BATCH)
    it = iter(dl)
    next(it)
    start, n = time.perf_counter(), 0
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(dl)
            b = next(it)
        n += b.image.shape[0]
    return n / (time.perf_counter() - start)


def bench_train_step(root: Path, stage: str, experiment: str, device: torch.device, steps: int, phase: int = 2) -> tuple[float, int]:
    """(samples/s, batch size) of the real training step: the stage's LightningModule built from the experiment's
    config, ``compute_loss`` + backward + its optimizer's step, on a batch from the training loader. The refiner
    runs in ``phase`` (1: flow + mask, one iteration; 2: pose + aux over ``n_iter_train`` unrolled iterations with
    in-loop re-rendering), as ``training_step`` does."""
    dl, dm = loader(root, stage, experiment, 0)
    batch = next(iter(dl)).to(device)
    module, _ = stage_module(stage, experiment, dm.models)
    module = module.to(device).train()
    if stage == "refine":
        module.set_phase(phase)
    opt = optimizer_of(module)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        if stage == "rough":
            loss = module.compute_loss(batch)[1].loss
        else:
            loss = module.compute_loss(batch)[0].total
        loss.backward()
        opt.step()

    times = wall_times(step, device, 1, steps)
    B = int(batch.image.shape[0])
    return B / times[len(times) // 2], B


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default=None)
    ap.add_argument("--threads", type=int, default=0, help="torch threads of the training step (0: torch's default); 1 "
                    "keeps the figures steady on cores shared with other jobs")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device) if args.device else default_device()
    quick = args.quick
    scenes, images = (2, 2) if quick else (4, 4)
    width, height = (640, 480)
    crop = 96 if quick else 240
    print(f"machine: {machine_info(device)}")
    tmp = Path(tempfile.mkdtemp(prefix="kspecpose_bench_data_"))
    try:
        rates = {}
        for w in (0, 2):
            rates[w] = bench_generate(tmp, scenes, images, w, width, height)
            label = "1 process" if w == 0 else f"{w} worker processes"
            print(f"generate {width}x{height}, {scenes * images} images, {label}: {rates[w]:.2f} images/s")
        print(f"generate scaling 2 workers / 1 process: {rates[2] / rates[0]:.2f}x")
        print(f"flow ground truth {crop}x{crop}, batch 32 (torch): {bench_flow(32, crop, device):.0f} pairs/s")
        root = tmp / "gen_w0"
        experiment = "cpu_quick" if quick else "paper"
        steps = 2 if quick else 3
        for stage, phases in (("rough", (None,)), ("refine", (1, 2))):
            loads = {w: bench_loader(root, stage, experiment, w, 4 if quick else 6) for w in (0, 2)}
            for phase in phases:
                train, B = bench_train_step(root, stage, experiment, device, steps, phase or 2)
                what = f"{stage} step" + (f" phase {phase}" if phase else "")
                for w, load in loads.items():
                    verdict = "loader-bound" if load < train else "compute-bound"
                    print(f"{stage:6s} crops {crop} ({experiment}): loader ({w} workers) {load:7.1f} samples/s vs "
                          f"training {what} (batch {B}) {train:7.1f} samples/s -> {verdict}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
