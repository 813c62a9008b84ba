"""``kspecpose predict IMAGE --K fx,fy,cx,cy --checkpoint-dir DIR --out overlay.png``: poses as JSON and an overlay PNG."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from kspecpose.atomic import atomic_write

log = logging.getLogger(__name__)

class PredictError(Exception):
    """A user error: printed as one line, exit code 2."""


def parse_K(value: str) -> np.ndarray:
    """``fx,fy,cx,cy``, nine numbers (row-major), or a BOP ``scene_camera.json`` (optionally ``FILE:im_id``)."""
    p = Path(value.rsplit(":", 1)[0] if ":" in value and not Path(value).exists() else value)
    if p.suffix == ".json":
        from kspecpose.data.bop import load_scene_camera

        if not p.is_file():
            raise PredictError(f"--K: camera file {p} not found")
        cams = load_scene_camera(p)
        if not cams:
            raise PredictError(f"--K: {p} holds no cameras")
        tail = value.rsplit(":", 1)[1] if ":" in value and not Path(value).exists() else None
        if tail is not None and not tail.strip().isdecimal():
            raise PredictError(f"--K: expected FILE.json:IM_ID with an integer image id, got {tail!r} after the ':'")
        im_id = int(tail) if tail is not None else sorted(cams)[0]
        if im_id not in cams:
            raise PredictError(f"--K: {p} has no camera for image {im_id}")
        return np.asarray(cams[im_id]["cam_K"], dtype=np.float64).reshape(3, 3)
    try:
        nums = [float(v) for v in value.split(",")]
    except ValueError as exc:
        raise PredictError(f"--K: expected fx,fy,cx,cy (4 numbers), 9 numbers, or a scene_camera.json file, got {value!r}") from exc
    if len(nums) == 4:
        fx, fy, cx, cy = nums
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    if len(nums) == 9:
        return np.asarray(nums, dtype=np.float64).reshape(3, 3)
    raise PredictError(f"--K: expected 4 or 9 numbers, got {len(nums)}")


def read_image(path: str) -> np.ndarray:
    """The photo as ``(H, W, 3)`` uint8: 8-16-bit, gray or RGB(A), by :func:`kspecpose.data.bop.read_image_uint8`."""
    from kspecpose.data.bop import read_image_uint8

    p = Path(path)
    if not p.is_file():
        raise PredictError(f"{p}: image not found")
    try:
        return read_image_uint8(p)
    except ValueError as exc:
        raise PredictError(f"{p}: cannot read the image ({exc})") from exc


def parse_counts(text: str, objects: dict) -> dict[int, int]:
    """``--counts`` as ``{obj_id: n}``: ``PART:N`` pairs, PART an object id or name of ``objects``.

    Example:
        >>> from types import SimpleNamespace as M
        >>> parse_counts("pulley:2, 3:1", {1: M(name="pulley"), 3: M(name="nut")})
        {1: 2, 3: 1}
    """
    from kspecpose.known_counts import check_counts

    names = {str(getattr(m, "name", k)): int(k) for k, m in objects.items()}
    out: dict[int, int] = {}
    for item in (i.strip() for i in text.split(",") if i.strip()):
        part, sep, n = item.rpartition(":")
        if not sep or not n.strip().isdecimal() or not n.strip().isascii():
            raise PredictError(f"--counts: expected PART:N pairs (N a whole number), got {item!r}")
        part = part.strip()
        obj = names.get(part, int(part) if part.isdecimal() and part.isascii() else None)
        if obj is None:
            raise PredictError(f"--counts: unknown part {part!r}; known: {', '.join(sorted(names))}")
        out[obj] = out.get(obj, 0) + int(n)
    try:
        return check_counts(out, objects, what="--counts")
    except ValueError as exc:
        raise PredictError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kspecpose predict", description="Estimate 6D poses in one RGB image.")
    ap.add_argument("image", help="RGB image (png, jpg, ...)")
    ap.add_argument("--K", required=True, help="fx,fy,cx,cy | 9 numbers | a BOP scene_camera.json[:im_id]")
    ap.add_argument("--checkpoint-dir", default="checkpoints", help="folder with detect.ckpt, rough.ckpt, refine.ckpt (and identify.ckpt, box_refine.ckpt where trained)")
    ap.add_argument("--out", default=None, help="overlay PNG to write")
    ap.add_argument("--objects", default=None, help="comma-separated built-in names/ids or mesh files, or a BOP models folder (default: the objects the checkpoints were trained on)")
    ap.add_argument("--rough", default=None, choices=["net", "template"], help="rough stage: the trained net (default) or edge templates")
    ap.add_argument("--dist", default=None, metavar="K1,K2,P1,P2[,K3,...]",
                    help="the lens's OpenCV distortion coefficients (4, 5, 8, 12 or 14): the image is undistorted with K kept "
                         "before the poses are found, --box is read in the photo's pixels, and the overlay is drawn on the undistorted image")
    ap.add_argument("--box", default=None, help="x1,y1,x2,y2 of one object (skips the detector); needs --obj-id")
    ap.add_argument("--obj-id", type=int, default=None,
                    help="object id of --box: a built-in part's (1-5), or a mesh file's of --objects, numbered 6, 7, ... in the order given")
    ap.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "in", "m"],
                    help="units of the mesh files in --objects (default auto: mm, or m for a part under 1 unit across)")
    ap.add_argument("--counts", default=None, metavar="PART:N[,PART:N...]",
                    help="what the image holds, by object id or name (a kitting tray's contents, BOP19's targets): the "
                         "detector's boxes are posed as the counted parts only and at most N poses of each come back, "
                         "the surest first (a box one past its part's count may take its runner-up part)")
    ap.add_argument("--n-iter", type=int, default=None, help="refiner iterations")
    ap.add_argument("--edge-align", action="store_true", help="run the edge-alignment refiner after the cascade")
    ap.add_argument("--working-range", default=None, metavar="ZMIN,ZMAX",
                    help="depths in mm at which the camera sees the parts: a pose outside scores 0, and a detector's box "
                         "answered outside it is tried as the other parts (default: no range)")
    ap.add_argument("--score-threshold", type=float, default=None, help="default: the detector checkpoint's own (model.score_threshold)")
    ap.add_argument("--hidden-below", type=float, default=None, metavar="SHARE",
                    help="drop a pose less than this share of whose silhouette lies in front of the image's other poses "
                         "(a part found whole and in pieces; 0 keeps every pose; default: the estimator's, "
                         "kspecpose.occlusion.HIDDEN_BELOW)")
    ap.add_argument("--device", default=None)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return _run(args)
    except PredictError as exc:
        print(f"kspecpose predict: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:
        print(f"kspecpose predict: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import torch
    from PIL import Image

    from kspecpose.pipeline import PoseEstimator, intrinsics_to_tensor

    image = read_image(args.image)
    K = intrinsics_to_tensor(parse_K(args.K), image.shape[0], image.shape[1])
    objects = None
    if args.units != "auto" and not (args.objects and not Path(args.objects).is_dir()):
        raise PredictError("--units: applies to the mesh files of --objects (a BOP models folder is in mm by definition)")
    if args.objects:
        objects = args.objects if Path(args.objects).is_dir() else [o.strip() for o in args.objects.split(",") if o.strip()]
        if args.units != "auto" and not isinstance(objects, str):
            from kspecpose.data.scenes import resolve_models

            objects = resolve_models(objects, units=args.units)
    ckpt = Path(args.checkpoint_dir)
    det = ckpt / "detect.ckpt"
    boxes = obj_ids = None
    if args.box:
        if args.obj_id is None:
            raise PredictError("--box needs --obj-id")
        try:
            boxes = torch.tensor([[float(v) for v in args.box.split(",")]])
        except ValueError as exc:
            raise PredictError(f"--box: expected x1,y1,x2,y2, got {args.box!r}") from exc
        if boxes.shape != (1, 4):
            raise PredictError(f"--box: expected 4 numbers, got {boxes.numel()}")
        obj_ids = [args.obj_id]
        if args.counts:
            raise PredictError("--counts: names the detector's boxes; --box comes with its --obj-id")
    elif not det.is_file():
        raise PredictError(f"{det} not found: train the detector (python train.py stage=detect checkpoint_dir={ckpt}) or pass --box/--obj-id")
    dist = None
    if args.dist:
        try:
            dist = [float(v) for v in args.dist.split(",")]
        except ValueError as exc:
            raise PredictError(f"--dist: expected comma-separated numbers k1,k2,p1,p2[,k3,...], got {args.dist!r}") from exc
        from kspecpose.estimator_inputs import PoseEstimatorInputError, distortion_to_tensor

        try:
            distortion_to_tensor(dist)
        except PoseEstimatorInputError as exc:
            raise PredictError(f"--dist: {exc}") from exc
    template = None
    if args.working_range:
        from kornia.core.exceptions import BaseError

        from kspecpose.coarse import VerifySettings

        # VerifySettings owns the rule (two finite depths, 0 < ZMIN < ZMAX); the CLI only words its refusal.
        try:
            wr = VerifySettings(working_range=[float(v) for v in args.working_range.split(",")]).working_range
        except (ValueError, BaseError) as exc:
            raise PredictError(f"--working-range: expected ZMIN,ZMAX in mm with 0 < ZMIN < ZMAX, got {args.working_range!r}") from exc
        template = {"verify": {"working_range": list(wr)}}
    rough = "template" if args.rough == "template" else ckpt / "rough.ckpt"
    refine = ckpt / "refine.ckpt"
    if args.rough != "template" and not (ckpt / "rough.ckpt").is_file():
        raise PredictError(f"{ckpt / 'rough.ckpt'} not found: train it (python train.py stage=rough), or pose without "
                           "training: --rough template")
    if args.rough != "template" and not refine.is_file():
        log.warning("%s not found: poses are the rough stage's, unrefined", refine)
    from kspecpose.occlusion import HIDDEN_BELOW

    hidden_below = HIDDEN_BELOW if args.hidden_below is None else args.hidden_below
    if not 0.0 <= hidden_below <= 1.0:
        raise PredictError(f"--hidden-below: expected a share in [0, 1], got {hidden_below}")
    est = PoseEstimator.from_checkpoints(
        detector=det if boxes is None else None,
        # The box classifier (python train.py stage=identify) labels the detector's boxes where it was trained.
        identifier=(ckpt / "identify.ckpt") if boxes is None and (ckpt / "identify.ckpt").is_file() else None,
        # So does the box refiner (python train.py stage=box_refine) read the detector's boxes again.
        box_refiner=(ckpt / "box_refine.ckpt") if boxes is None and (ckpt / "box_refine.ckpt").is_file() else None,
        rough=rough,
        refiner=refine if refine.is_file() and args.rough != "template" else None,
        objects=objects,
        n_iter=args.n_iter,
        edge_align=args.edge_align or args.rough == "template",
        device=args.device,
        score_threshold=args.score_threshold,
        template=template,
        hidden_below=hidden_below,
    )
    # The names of --counts are the estimator's objects' (a checkpoint's own, or --objects).
    counts = parse_counts(args.counts, est.objects) if args.counts else None
    poses = est.estimate(image, K, boxes=boxes, obj_ids=obj_ids, dist=dist, counts=counts)
    print(json.dumps({"image": str(args.image), "undistorted": dist is not None, "poses": [p.to_json() for p in poses]}, indent=2))
    if args.out:
        from kspecpose.viz import draw_pose_overlay

        if dist is not None:
            # The poses project with K alone onto the undistorted image: the overlay is drawn there.
            from kspecpose.geometry.distortion import undistort_photo

            image = undistort_photo(image, K, dist)
        pic = draw_pose_overlay(image, K, poses, est.objects)
        out = Path(args.out)
        atomic_write(out, lambda tmp: Image.fromarray(pic).save(tmp), suffix=".png")
        print(f"wrote {out}", file=sys.stderr)
    return 0
