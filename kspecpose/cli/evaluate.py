"""``kspecpose evaluate``: per-object ADD / ADD-S / AUC / MSSD / MSPD tables, a BOP19 results CSV and the iteration curve."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

MODES = ("cascade", "rough", "template", "refine", "edge_align", "refine+edge_align", "results")
# Modes that run the estimator on whole images, so they can write results without ground truth.
PREDICT_MODES = ("cascade", "template")


def _refine_note(path: Path) -> str:
    """``''``, or a warning for a refiner saved in phase 1 (its pose head untrained: it returns its input pose)."""
    from kspecpose.lit.checkpoint_objects import read_checkpoint_info

    return " (phase-1 checkpoint: pose head untrained)" if read_checkpoint_info(path).refine_phase == 1 else ""


def _detector_inference(cfg: DictConfig) -> dict | None:
    """The settings of ``detector_inference`` that are set (not null), as a plain dict; None when none is."""
    d = cfg.get("detector_inference")
    if d is None:
        return None
    d = OmegaConf.to_container(d, resolve=True) if OmegaConf.is_config(d) else dict(d)
    d = {k: v for k, v in d.items() if v is not None}
    return d or None


def _box_stage(cfg: DictConfig, ckpt: Path | None, key: str) -> Path | None:
    """``checkpoint_dir/identify.ckpt`` (``key='identifier'``, the box classifier) or ``box_refine.ckpt`` (``'box_refiner'``, the
    box refiner) where the detector's boxes are used, ``cfg[key]`` is on and the checkpoint exists."""
    if ckpt is None or cfg.boxes != "detector" or not cfg.get(key, True):
        return None
    path = ckpt / {"identifier": "identify.ckpt", "box_refiner": "box_refine.ckpt"}[key]
    return path if path.is_file() else None


def _identifier(cfg: DictConfig, ckpt: Path | None) -> Path | None:
    return _box_stage(cfg, ckpt, "identifier")


def _box_refiner(cfg: DictConfig, ckpt: Path | None) -> Path | None:
    return _box_stage(cfg, ckpt, "box_refiner")


def _boxes_title(cfg: DictConfig, ckpt: Path | None) -> str:
    """Where the boxes come from, for the log and the table title: GT boxes, or the detector and its box stages."""
    if cfg.mode == "rough" or cfg.boxes == "gt":
        return "GT boxes"
    return "detector" + (" + box refiner" if _box_refiner(cfg, ckpt) else "") + (" + box classifier" if _identifier(cfg, ckpt) else "")


def _cascade_stages(cfg: DictConfig, est, refine_ckpt: Path, ckpt: Path | None) -> str:
    """What the cascade runs, for the log and the table title (a missing refine.ckpt must not pass as a cascade)."""
    parts = [_boxes_title(cfg, ckpt), "rough net"]
    if est.refiner is not None:
        parts.append(f"refiner x{est.refiner.n_iter}{_refine_note(refine_ckpt)}")
    elif cfg.mode == "cascade":
        log.warning("%s not found: mode=cascade runs without a refiner (poses are the rough stage's)", refine_ckpt)
        parts.append("no refiner: refine.ckpt not found")
    if est.edge_refiner is not None:
        parts.append("edge alignment")
    return " -> ".join(parts)


def _template_settings(cfg: DictConfig, quiet: bool = False) -> dict:
    """``cfg.template`` as the estimator's dict, with ``verify.working_range: auto`` resolved from the split's
    ``kspecpose_generate.json`` (:func:`~kspecpose.data.generated_working_range`; no range for a dataset not
    generated here)."""
    from kspecpose.data.generate import WORKING_RANGE_MARGIN, generated_working_range

    tpl = OmegaConf.to_container(cfg.template, resolve=True)
    verify = dict(tpl.get("verify") or {})
    if verify.get("working_range") == "auto":
        wr = generated_working_range(cfg.data_root, cfg.split)
        verify["working_range"] = None if wr is None else list(wr)
        if wr is None and not quiet:
            log.info("template.verify.working_range=auto: %s/%s was not written by kspecpose generate, so no working range "
                     "(set template.verify.working_range=[z_min,z_max] in mm)", cfg.data_root, cfg.split)
        elif not quiet:
            log.info("template.verify.working_range=auto: poses verify only at %.0f-%.0f mm (the split's camera distances "
                     "/ and x %g)", *wr, WORKING_RANGE_MARGIN)
        tpl["verify"] = verify
    return tpl


def _dataset_and_models(cfg: DictConfig):
    """The split and the models it is scored on (``objects``: the dataset's own names or ids)."""
    from kspecpose.data.bop import BopDataset, resolve_obj_ids

    dataset = BopDataset(cfg.data_root, cfg.split)
    models = dataset.models
    if cfg.objects is not None:
        # Names are the dataset's own: built-in names mean nothing on T-LESS.
        wanted = set(resolve_obj_ids(list(cfg.objects), dataset.models_dir))
        models = {k: v for k, v in models.items() if k in wanted}
    return dataset, models


def _counts_source(cfg: DictConfig, models: dict):
    """``known_counts=true``: each image's known contents for ``PoseEstimator.estimate(counts=)``, or ``None``.

    An annotated split gives its targets as BOP19 counts them (the instances at least 10 % visible, as the matching
    counts them); ``predict_only=true`` reads ``data_root/test_targets_bop19.json``. Only the detector's boxes are
    named by them: GT boxes carry their ids.
    """
    if not bool(cfg.get("known_counts", False)):
        return None
    if _boxes(cfg) != "detector" or cfg.mode not in ("cascade", "template"):
        raise ValueError(f"known_counts=true: names the detector's boxes (mode=cascade or template with boxes=detector), not mode={cfg.mode} "
                         f"boxes={_boxes(cfg)}")
    from kspecpose.evaluation.runner import TARGET_VISIB_FRACT
    from kspecpose.known_counts import read_targets, scene_counts

    if bool(cfg.get("predict_only", False)):
        targets = read_targets(Path(cfg.data_root) / "test_targets_bop19.json")
        return lambda scene: {o: n for o, n in targets.get((scene.scene_id, scene.im_id), {}).items() if o in models and n > 0}
    return lambda scene: scene_counts(scene.obj_ids, scene.visib_fract, models, TARGET_VISIB_FRACT)


# Settings of the scoring and the run, not of the estimates: a stopped run started again with other values of these
# still reads its journal back.
_RUN_ONLY = ("output_dir", "title", "max_images", "workers", "resume", "add_threshold", "add_s_threshold", "num_points")
_CHECKPOINTS = ("detect.ckpt", "box_refine.ckpt", "identify.ckpt", "rough.ckpt", "refine.ckpt")


def _files_stamp(paths) -> list:
    # Name, size and modification time of each file: a retrained checkpoint or a split written again is another.
    return [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in sorted(paths) if p.is_file()]


def _source_digest() -> str:
    """A digest of the package's own source files: estimates of other code are not read back."""
    import hashlib

    import kspecpose

    h = hashlib.blake2b(digest_size=12)
    root = Path(kspecpose.__file__).resolve().parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _journal(cfg: DictConfig, ckpt: Path | None):
    """The estimate journal of this evaluation in ``output_dir/.journal`` (emptied first with ``resume=false``).

    Its fingerprint holds every setting but ``_RUN_ONLY`` (the template settings as resolved: ``working_range: auto``
    is the split's range), the checkpoints and the split's annotation files by size and time, and the package's
    source: a stopped run resumes only with the same estimator on the same images.
    """
    from kspecpose.data.bop import find_models_dir
    from kspecpose.evaluation.journal import EstimateJournal, settings_fingerprint

    settings = {k: v for k, v in OmegaConf.to_container(cfg, resolve=True).items() if k not in _RUN_ONLY}
    if cfg.mode == "template":
        settings["template"] = _template_settings(cfg, quiet=True)
    settings["checkpoints"] = _files_stamp([ckpt / n for n in _CHECKPOINTS]) if ckpt is not None else []
    split = Path(cfg.data_root) / str(cfg.split)
    settings["split"] = _files_stamp([*split.glob("*/scene_gt*.json"), *split.glob("*/scene_camera.json"),
                                      *find_models_dir(cfg.data_root).glob("*"),
                                      *([Path(cfg.data_root) / "test_targets_bop19.json"] if cfg.get("known_counts", False) else [])])
    settings["source"] = _source_digest()
    folder = Path(cfg.output_dir) / ".journal"
    try:
        return EstimateJournal(folder, settings_fingerprint(settings), fresh=not bool(cfg.get("resume", True)))
    except OSError as exc:
        raise ValueError(f"output_dir: cannot write the evaluation's journal {folder} ({exc})") from exc


def _warm_templates(est) -> None:
    """Builds or loads the template cache once before the workers start (each would otherwise build a cold one)."""
    matcher = getattr(getattr(est, "rough", None), "matcher", None)
    if matcher is not None and hasattr(matcher, "prepare"):
        matcher.prepare()


def _estimate_share(payload: dict, queue, threads: int) -> None:
    """A worker of ``workers=N``: builds the estimator as the parent did and estimates the images it takes."""
    import torch

    from kspecpose.evaluation.journal import EstimateJournal
    from kspecpose.evaluation.runner import estimate_images
    from kspecpose.evaluation.workers import image_queue

    torch.set_num_threads(int(threads))
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    cfg = OmegaConf.create(payload["cfg"])
    dataset, models = _dataset_and_models(cfg)
    est, _ = _pose_estimator(cfg, models, Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None)
    journal = EstimateJournal(payload["journal"], payload["fingerprint"])
    estimate_images(est, dataset, models, journal, image_queue(queue), boxes=_boxes(cfg), min_visib_fract=float(cfg.min_visib_fract),
                    counts=_counts_source(cfg, models))


def _boxes(cfg: DictConfig) -> str:
    """Where the poses of ``mode=cascade | rough | template`` start: ``'gt'`` or ``'detector'`` (rough: always GT)."""
    return "gt" if cfg.mode == "rough" else cfg.boxes


def _pose_estimator(cfg: DictConfig, models: dict, ckpt: Path | None):
    """The estimator of ``mode=cascade | rough | template`` and what it runs (for the log and the table title)."""
    from kspecpose.occlusion import HIDDEN_BELOW
    from kspecpose.pipeline import PoseEstimator

    hidden_below = float(cfg.get("hidden_below", HIDDEN_BELOW))
    if cfg.mode == "template":
        if cfg.boxes not in ("gt", "detector"):
            raise ValueError(f"boxes: expected gt or detector, got {cfg.boxes!r}")
        if cfg.boxes == "detector" and (ckpt is None or not (ckpt / "detect.ckpt").is_file()):
            raise FileNotFoundError(f"mode=template boxes=detector needs {ckpt}/detect.ckpt (or boxes=gt)")
        refine_ckpt = ckpt / "refine.ckpt" if ckpt is not None else None
        learned = bool(cfg.get("template_refiner", False))
        if learned and (refine_ckpt is None or not refine_ckpt.is_file()):
            raise FileNotFoundError(f"mode=template template_refiner=true needs {refine_ckpt} (a trained refiner)")
        est = PoseEstimator.from_checkpoints(
            detector=(ckpt / "detect.ckpt") if cfg.boxes == "detector" else None,
            identifier=_identifier(cfg, ckpt),
            box_refiner=_box_refiner(cfg, ckpt),
            rough="template",
            refiner=refine_ckpt if learned else None,
            objects=models,
            n_iter=cfg.n_iter,
            render_backend=cfg.render_backend,
            device=cfg.device,
            score_threshold=cfg.get("score_threshold"),
            detector_inference=_detector_inference(cfg),
            hidden_below=hidden_below,
            template=_template_settings(cfg),
        )
        stages = _boxes_title(cfg, ckpt) + " -> training-free: templates -> EdgeAlign -> look-alike turns -> tilts -> spins -> verification"
        if learned:
            stages += f" -> refiner x{est.refiner.n_iter}{_refine_note(refine_ckpt)} (kept only where it verifies better)"
    else:
        refine_ckpt = ckpt / "refine.ckpt"
        est = PoseEstimator.from_checkpoints(
            detector=(ckpt / "detect.ckpt") if cfg.mode == "cascade" and cfg.boxes == "detector" else None,
            identifier=_identifier(cfg, ckpt) if cfg.mode == "cascade" else None,
            box_refiner=_box_refiner(cfg, ckpt) if cfg.mode == "cascade" else None,
            rough=ckpt / "rough.ckpt",
            refiner=refine_ckpt if cfg.mode == "cascade" and refine_ckpt.is_file() else None,
            objects=models,
            n_iter=cfg.n_iter,
            edge_align=bool(cfg.edge_align) and cfg.mode == "cascade",
            render_backend=cfg.render_backend,
            device=cfg.device,
            score_threshold=cfg.get("score_threshold"),
            detector_inference=_detector_inference(cfg),
            hidden_below=hidden_below,
        )
        stages = _cascade_stages(cfg, est, refine_ckpt, ckpt)
    return est, stages


def run(cfg: DictConfig):
    """Run one evaluation as configured (``conf/evaluate.yaml``); returns the :class:`EvaluationReport`."""
    import torch

    from kspecpose.evaluation.report import EvaluationReport, write_bop19_csv, write_report
    from kspecpose.evaluation.runner import NoiseProtocol, evaluate_cascade, evaluate_noisy_init, predict_split

    if cfg.mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {cfg.mode!r}")
    predict_only = bool(cfg.get("predict_only", False))
    if predict_only and (cfg.mode not in PREDICT_MODES or cfg.boxes != "detector"):
        raise ValueError(f"predict_only=true: needs mode={' or '.join(PREDICT_MODES)} with boxes=detector (the other modes start from ground truth)")
    dataset, models = _dataset_and_models(cfg)
    counts = _counts_source(cfg, models)  # checks known_counts for every mode
    ckpt = Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None
    names = {k: getattr(m, "name", f"obj_{k:06d}") for k, m in models.items()}
    kw = dict(max_images=cfg.max_images, min_visib_fract=float(cfg.min_visib_fract), num_points=int(cfg.num_points))
    stages = ""
    journal = None
    if cfg.mode == "results":
        from kspecpose.evaluation.replay import ResultsReplay

        if not cfg.get("results"):
            raise ValueError("mode=results: set results=PATH, a BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
        replay = ResultsReplay(cfg.results, obj_ids=dataset.models)  # the dataset's every object: `objects` may select some
        stages = f"results file {cfg.results}"
        log.info("kspecpose evaluate: scoring %s", cfg.results)
        tables = evaluate_cascade(replay, dataset, models, boxes="detector", **kw)
        unused = replay.unused_images()
        if unused:
            log.warning("%s: %d images are not in %s/%s (or beyond max_images) and were not scored",
                        cfg.results, len(unused), cfg.data_root, cfg.split)
    elif cfg.mode in ("cascade", "rough", "template"):
        est, stages = _pose_estimator(cfg, models, ckpt)
        if counts is not None:
            stages += " (each image's counts known: at most that many poses of each part)"
        log.info("kspecpose evaluate: %s", stages)
        if est.occlusion is not None:
            log.info("kspecpose evaluate: a pose less than %.0f %% visible in front of the image's other poses is dropped (hidden_below)",
                     100 * est.occlusion.hidden_below)
        inner = getattr(est, "detector", None)
        while inner is not None and not hasattr(inner, "net") and hasattr(inner, "detector"):
            inner = inner.detector  # the CenterNet under a box refiner or classifier
        net = getattr(inner, "net", None)
        if net is not None and hasattr(net, "set_inference"):
            log.info("kspecpose evaluate: detector at test scales %s, box voting %s, mirrored pass %s",
                     list(net.test_scales), net.box_voting, net.test_flip)
        boxes = _boxes(cfg)
        journal = _journal(cfg, ckpt)
        workers = int(cfg.get("workers", 1))
        n_images = len(dataset) if cfg.max_images is None else min(len(dataset), int(cfg.max_images))
        done = set(journal.done())
        todo = [i for i in range(n_images) if i not in done]
        if len(todo) < n_images:
            log.info("kspecpose evaluate: %d of %d images read back from %s (a resumed run)", n_images - len(todo), n_images, journal.folder)
        if workers > 1 and str(getattr(est, "device", "cpu")).startswith("cuda"):
            raise ValueError(f"workers={workers}: several workers on one GPU compete for it; use workers=1 there "
                             "(workers are for CPU cores)")
        if workers > 1 and todo:
            from kspecpose.evaluation.workers import run_workers

            _warm_templates(est)
            threads = max(1, torch.get_num_threads() // workers)
            log.info("kspecpose evaluate: %d workers of %d thread(s) each", workers, threads)
            payload = {"cfg": OmegaConf.to_container(cfg, resolve=True), "journal": str(journal.folder), "fingerprint": journal.fingerprint}
            run_workers(_estimate_share, payload, journal, todo, workers, threads)
        if predict_only:
            images = predict_split(est, dataset, max_images=cfg.max_images, journal=journal, counts=counts)
            write_bop19_csv(Path(cfg.output_dir) / "results_bop19.csv", images)
            log.info("predict_only: %d estimates in %d images, not scored", sum(len(i.estimates) for i in images), len(images))
            journal.remove()
            return EvaluationReport()
        tables = evaluate_cascade(est, dataset, models, boxes=boxes, journal=journal, counts=counts, **kw)
    else:
        from kspecpose.refine import EdgeAlignRefiner

        refine = None
        stages = "edge alignment" if cfg.mode == "edge_align" else ""
        if cfg.mode in ("refine", "refine+edge_align"):
            from kspecpose.lit import RefinerModule
            from kspecpose.lit.checkpoint_objects import checkpoint_models

            path = ckpt / "refine.ckpt"
            if not path.is_file():
                raise FileNotFoundError(f"{path} not found: mode={cfg.mode} needs a trained refiner")
            checkpoint_models([path], models)  # names the checkpoint on a mismatch
            module = RefinerModule.load_from_checkpoint(str(path), map_location=torch.device("cpu"), objects=models)
            post = EdgeAlignRefiner(models) if cfg.mode == "refine+edge_align" else None
            refine = module.make_refiner(n_iter=cfg.n_iter, render_backend=cfg.render_backend, post=post)
            stages = f"refiner x{refine.n_iter}{_refine_note(path)}" + (" -> edge alignment" if post is not None else "")
        else:
            refine = EdgeAlignRefiner(models)
        n = NoiseProtocol(**OmegaConf.to_container(cfg.noise))  # type: ignore[arg-type]
        tables = evaluate_noisy_init(refine, dataset, models, noise=n, seed=int(cfg.seed), **kw)
    ran = f" [{stages}]" if stages else ""
    title = f"{cfg.title}{ran}" if cfg.title else f"kspecpose evaluate: mode={cfg.mode}{ran}, {cfg.data_root}/{cfg.split}"
    rep = write_report(cfg.output_dir, tables, names, float(cfg.add_threshold), float(cfg.add_s_threshold), title=title)
    if journal is not None:
        journal.remove()  # the report holds every estimate now (results_bop19.csv)
    return rep


def main(argv: list[str] | None = None) -> int:
    from kspecpose.training import compose_config

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print("usage: kspecpose evaluate [key=value ...]   (see conf/evaluate.yaml)")
        return 0
    from kspecpose.evaluation.workers import WorkerError

    try:
        cfg = compose_config(argv, config_name="evaluate")
        rep = run(cfg)
    except (FileNotFoundError, ValueError, WorkerError) as exc:
        print(f"kspecpose evaluate: {exc}", file=sys.stderr)
        return 2
    if cfg.get("predict_only", False):
        print(f"wrote {cfg.output_dir}/results_bop19.csv (poses only: predict_only=true, nothing scored)")
        return 0
    print(rep.markdown())
    print(f"wrote {cfg.output_dir}/table.md, table.csv, iterations.csv, per_instance.csv, results_bop19.csv")
    return 0
