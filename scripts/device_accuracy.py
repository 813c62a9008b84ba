"""The prepared GPU run's driver (``scripts/device_accuracy.sh OUT_DIR`` calls it after installing).

    python scripts/device_accuracy.py OUT_DIR [--tiny] [key=value ...]     # conf/device_accuracy.yaml

`kspecpose demo`'s steps (kspecpose/cli/demo.py) at the paper's sizes, each timed and each allowed to fail without
stopping the rest: generate the train and test splits, train every stage for a wall-clock budget, evaluate the
cascade (``mode=cascade``, detector boxes) and the training-free cascade (``mode=template boxes=gt``), draw the loss
curves and an overlay. OUT_DIR gets only small files, flat: ``summary.md`` (rewritten after every step, so a run
cut short still leaves one), ``timings.csv``, ``table_cascade.csv``, ``table_template.csv``, ``loss_curves.png``,
``overlay.png`` (and the script's ``log.txt``); data, checkpoints and runs stay in ``work_dir``.
The exit status is 1 when a step failed.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import re
import shutil
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]
# What the device tool brings back from its $OUT: files of at most 16 MiB, at most 8 of them.
MAX_FILE_BYTES = 16 * 2**20
MAX_FILES = 8


@dataclass
class StepRecord:
    """One timed step: ``status`` is ``ok``, ``failed`` or ``skipped``; ``detail`` says what it did or why not."""

    name: str
    seconds: float
    status: str
    detail: str = ""


@dataclass
class StageRecord:
    """One training stage: its budget, how far it got (from the CSV log) and its last validation metrics."""

    stage: str
    budget_s: int
    steps: int | None = None
    epochs: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)


def max_time(seconds: int) -> str:
    """Lightning's ``max_time`` as ``DD:HH:MM:SS`` (a Hydra override needs the quoted string form).

    Example:
        >>> max_time(3725)
        '00:01:02:05'
    """
    h, rest = divmod(int(seconds), 3600)
    m, s = divmod(rest, 60)
    return f"{h // 24:02d}:{h % 24:02d}:{m:02d}:{s:02d}"


def stage_budget(cfg: Any, stage: str, elapsed_s: float, remaining: list[str]) -> int:
    """The stage's training budget, s: its ``budget_s``, shrunk when the run is behind its deadline.

    The stages still to run (``remaining``, this one included) share ``deadline_s - reserve_s - elapsed_s`` in the
    proportions of their budgets; none gets more than its own budget or less than ``min_stage_s``.
    """
    want = float(cfg.budget_s[stage])
    total = sum(float(cfg.budget_s[s]) for s in remaining)
    left = float(cfg.deadline_s) - float(cfg.reserve_s) - elapsed_s
    scale = min(1.0, max(0.0, left) / total) if total > 0 else 1.0
    return int(max(float(cfg.min_stage_s), want * scale))


def train_extra(cfg: Any, stage: str, budget_s: int) -> list[str]:
    """A stage's overrides after ``train_overrides[stage]``: the common ones, the renderer, the budget and, when the
    stage it starts from has its checkpoint, ``model.init_checkpoint``."""
    extra = [str(o) for o in cfg.common_train_overrides]
    extra += [f"data.render_backend={cfg.render_backend}", f"+trainer.max_time='{max_time(budget_s)}'"]
    src = cfg.init_from.get(stage)
    if src and (Path(cfg.checkpoint_dir) / f"{src}.ckpt").is_file():
        extra.append(f"model.init_checkpoint={Path(cfg.checkpoint_dir) / f'{src}.ckpt'}")
    return extra


def latest_metrics_csv(run_dir: Path) -> Path | None:
    """The newest CSVLogger ``metrics.csv`` under ``run_dir/csv/version_*/`` (a resumed run writes a new version)."""
    found = sorted((run_dir / "csv").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[-1]))
    return found[-1] if found else None


def read_log(path: Path) -> dict[str, list[tuple[int, float]]]:
    """Every column of a CSVLogger file as (step, value) pairs, empty cells skipped."""
    out: dict[str, list[tuple[int, float]]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            step = int(float(row.get("step") or 0))
            for k, v in row.items():
                if k != "step" and v not in (None, ""):
                    out.setdefault(k, []).append((step, float(v)))
    return out


def plot_losses(runs: dict[str, Path], out: Path) -> list[str]:
    """Training-loss curves of each stage (one panel per stage) into ``out``; returns the stages drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = {s: read_log(p) for s, p in runs.items()}
    logs = {s: {k: v for k, v in lg.items() if k.startswith("train/") and "loss" in k} for s, lg in logs.items()}
    logs = {s: lg for s, lg in logs.items() if lg}
    if not logs:
        return []
    fig, axes = plt.subplots(1, len(logs), figsize=(4.5 * len(logs), 3.4), squeeze=False)
    for ax, (stage, lg) in zip(axes[0], logs.items()):
        for key, pts in sorted(lg.items()):
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=key.removeprefix("train/"), lw=1)
        ax.set_title(stage)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    from kspecpose.atomic import atomic_write

    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=90))
    plt.close(fig)
    return list(logs)


def gl_works() -> bool:
    """Whether headless OpenGL works here, asked of a child process so that this one holds no context."""
    code = "import sys; from kspecpose.render import gl_available; sys.exit(0 if gl_available() else 1)"
    try:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def device_name() -> str:
    import torch

    if torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} (torch {torch.__version__}, CUDA {torch.version.cuda})"
    return f"CPU, {os.cpu_count()} cores (torch {torch.__version__}; no GPU)"


def shown_metric(key: str) -> bool:
    """Whether the summary shows a logged metric: the validation means and the refiner's phase, not the per-object
    (``/obj_05``) or per-iteration (``_it2``) copies.

    Example:
        >>> [shown_metric(k) for k in ("val/add_0.1d", "val/add_0.1d/obj_05", "val/add_0.1d_it2", "train/phase")]
        [True, False, False, True]
    """
    return key == "train/phase" or (key.startswith("val/") and "/obj_" not in key and re.search(r"_it\d+$", key) is None)


def _fmt(v: float) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.4g}"


class DeviceRun:
    """The run's steps, their timings and the summary in OUT_DIR."""

    def __init__(self, cfg: Any, out_dir: Path, started_at: float, install_s: float, mode: str) -> None:
        self.cfg, self.out, self.started_at, self.mode = cfg, out_dir, started_at, mode
        self.steps: list[StepRecord] = [StepRecord("install", install_s, "ok", "imports checked")]
        self.stages: list[StageRecord] = []
        self.tables: dict[str, str] = {}
        self.figures: list[str] = []
        self.device = device_name()

    def elapsed(self) -> float:
        return time.time() - self.started_at

    def step(self, name: str, fn: Callable[[], str | None], needs: list[Path] | None = None) -> bool:
        """Run ``fn`` (returning a detail line) as a timed step; a failure is recorded, not raised."""
        missing = [str(p) for p in (needs or []) if not p.exists()]
        if missing:
            self.steps.append(StepRecord(name, 0.0, "skipped", f"missing {', '.join(missing)}"))
            self.write_summary()
            return False
        print(f"[device] {name} (at {self.elapsed():.0f} s)", flush=True)
        t0 = time.perf_counter()
        try:
            detail, status = fn() or "", "ok"
        except Exception as exc:  # a step's failure is reported, the next steps still run
            traceback.print_exc()
            detail, status = f"{type(exc).__name__}: {exc}".splitlines()[0][:300], "failed"
        rec = StepRecord(name, time.perf_counter() - t0, status, detail)
        self.steps.append(rec)
        print(f"[device] {name}: {status} in {rec.seconds:.1f} s {detail}", flush=True)
        self.write_summary()
        return status == "ok"

    def write_summary(self) -> None:
        total = self.elapsed()
        lines = [
            f"# kspecpose prepared GPU run ({self.mode})",
            "",
            f"- device: {self.device}",
            f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
            f"- experiment: {self.cfg.experiment}; render backend: {self.cfg.render_backend}; "
            f"data: {self.cfg.train_scenes} train + {self.cfg.test_scenes} test scenes x {self.cfg.images_per_scene} images",
            f"- total: {total:.0f} s (deadline {self.cfg.deadline_s} s)",
            "",
            "## Where the time went",
            "",
            "| step | seconds | status | detail |",
            "|---|---|---|---|",
            *[f"| {s.name} | {s.seconds:.1f} | {s.status} | {s.detail.replace('|', '/')} |" for s in self.steps],
            f"| total | {total:.1f} | | |",
            "",
            "## Training",
            "",
            "| stage | budget s | steps | epochs | last validation metrics |",
            "|---|---|---|---|---|",
        ]
        for st in self.stages:
            shown = ", ".join(f"{k} {_fmt(v)}" for k, v in sorted(st.metrics.items()) if shown_metric(k))
            lines.append(f"| {st.stage} | {st.budget_s} | {st.steps if st.steps is not None else '-'} | "
                         f"{st.epochs if st.epochs is not None else '-'} | {shown or '-'} |")
        for name, md in self.tables.items():
            lines += ["", f"## Evaluation: {name}", "", md.strip()]
        if self.figures:
            lines += ["", "## Figures", "", *[f"![{f}]({f})" for f in self.figures]]
        from kspecpose.atomic import atomic_write_text

        atomic_write_text(self.out / "summary.md", "\n".join(lines) + "\n")
        with open(self.out / ".timings.csv.tmp", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "seconds", "status", "detail"])
            for s in self.steps:
                w.writerow([s.name, f"{s.seconds:.2f}", s.status, s.detail])
            w.writerow(["total", f"{total:.2f}", "", ""])
        (self.out / ".timings.csv.tmp").replace(self.out / "timings.csv")

    def print_times(self) -> None:
        print("\n[device] where the time went:")
        for s in self.steps:
            print(f"  {s.name:<22} {s.seconds:7.1f} s  {s.status}  {s.detail}")
        print(f"  {'total':<22} {self.elapsed():7.1f} s")


def compose(argv: list[str], tiny: bool):
    from kspecpose.training import compose_config

    return compose_config(argv, config_name="device_accuracy_tiny" if tiny else "device_accuracy")


def run(out_dir: Path, overrides: list[str], tiny: bool, started_at: float, install_s: float) -> int:
    """Every step of the prepared run; returns the exit status (1 when a step failed)."""
    from omegaconf import OmegaConf

    from kspecpose.cli import demo

    cfg = compose(overrides, tiny)
    OmegaConf.set_struct(cfg, False)
    out_dir.mkdir(parents=True, exist_ok=True)
    work = Path(cfg.work_dir).resolve()
    if work == out_dir.resolve() or out_dir.resolve() in work.parents:
        raise ValueError(f"work_dir={work} is inside OUT_DIR={out_dir}: checkpoints and data must not go there")
    os.environ.setdefault("KSPECPOSE_CACHE_DIR", str(work / "cache"))
    if cfg.render_backend == "auto":
        cfg.render_backend = "gl" if gl_works() else "torch"
    cfg.generate_overrides = [*cfg.generate_overrides, f"backend={cfg.render_backend}"]
    rec = DeviceRun(cfg, out_dir, started_at, install_s, "tiny" if tiny else "paper sizes")
    print(f"[device] {rec.device}; render backend {cfg.render_backend}; work dir {work}", flush=True)

    def generate() -> str:
        res = demo.generate_splits(cfg)
        return "; ".join(f"{r.images} images in {r.seconds:.0f} s" for r in res)

    rec.step("generate", generate)
    train_dir = Path(cfg.data_root) / "train"
    stages = [str(s) for s in cfg.stages]
    for i, stage in enumerate(stages):
        budget = stage_budget(cfg, stage, rec.elapsed(), stages[i:])
        st = StageRecord(stage, budget)
        rec.stages.append(st)
        extra = train_extra(cfg, stage, budget)

        def train(stage: str = stage, st: StageRecord = st, extra: list[str] = extra) -> str:
            res = demo.train_stage(cfg, stage, extra)
            st.metrics = dict(res.metrics)
            log = latest_metrics_csv(Path(cfg.output_dir) / "runs" / stage)
            if log is not None:
                cols = read_log(log)
                st.steps = max((p[0] for pts in cols.values() for p in pts), default=0) + 1
                st.epochs = int(max((p[1] for p in cols.get("epoch", [])), default=0)) + 1
            return f"{st.steps} steps, {st.epochs} epochs in a {budget} s budget"

        rec.step(f"train {stage}", train, needs=[train_dir])

    # Without refine.ckpt the cascade runs (and says so in its table's title) on the rough stage's poses.
    ckpts = [Path(cfg.checkpoint_dir) / f"{s}.ckpt" for s in ("detect", "rough")]
    test_dir = Path(cfg.data_root) / "test"

    def evaluate(mode: str, boxes: str, name: str) -> Callable[[], str]:
        def go() -> str:
            folder = demo.evaluate_mode(cfg, mode, boxes)
            shutil.copyfile(folder / "table.csv", out_dir / f"table_{name}.csv")
            rec.tables[f"mode={mode} boxes={boxes}"] = (folder / "table.md").read_text()
            mean = next(r for r in csv.DictReader(open(folder / "table.csv")) if r["object"] == "mean")
            return ", ".join(f"{k} {mean[k]}" for k in ("ADD@0.1d", "ADD-S@0.1d", "MSSD@0.1d") if k in mean)

        return go

    rec.step("evaluate cascade", evaluate("cascade", "detector", "cascade"), needs=[test_dir, *ckpts])

    def overlay() -> str:
        shutil.copyfile(demo.draw_overlay(cfg), out_dir / "overlay.png")
        rec.figures.append("overlay.png")
        return "first test image"

    rec.step("overlay", overlay, needs=[test_dir, *ckpts])

    def losses() -> str:
        runs = {s: latest_metrics_csv(Path(cfg.output_dir) / "runs" / s) for s in stages}
        drawn = plot_losses({s: p for s, p in runs.items() if p is not None}, out_dir / "loss_curves.png")
        if not drawn:
            raise RuntimeError("no training stage logged a loss")
        rec.figures.append("loss_curves.png")
        return ", ".join(drawn)

    rec.step("loss curves", losses)
    if cfg.template_table:
        if rec.elapsed() > float(cfg.deadline_s):
            rec.steps.append(StepRecord("evaluate template", 0.0, "skipped", f"past the {cfg.deadline_s} s deadline"))
        else:
            rec.step("evaluate template", evaluate("template", "gt", "template"), needs=[test_dir])
    rec.write_summary()
    rec.print_times()
    return check_out_dir(out_dir) or int(any(s.status == "failed" for s in rec.steps))


def check_out_dir(out_dir: Path) -> int:
    """1 (with a message) when OUT_DIR holds a checkpoint, a folder, more than MAX_FILES files or a large file."""
    files = [p for p in out_dir.iterdir() if not p.name.startswith(".")]
    bad = [f"{p.name} is a folder" for p in files if p.is_dir()]
    bad += [f"{p.name} is a checkpoint" for p in files if p.suffix == ".ckpt"]
    bad += [f"{p.name} is {p.stat().st_size / 2**20:.1f} MiB" for p in files if p.is_file() and p.stat().st_size > MAX_FILE_BYTES]
    if len(files) > MAX_FILES:
        bad.append(f"{len(files)} files (at most {MAX_FILES})")
    for b in bad:
        print(f"[device] OUT_DIR {out_dir}: {b}", file=sys.stderr)
    return int(bool(bad))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", type=Path)
    p.add_argument("overrides", nargs="*", help="Hydra overrides of conf/device_accuracy.yaml")
    p.add_argument("--tiny", action="store_true", help="conf/device_accuracy_tiny.yaml (also KSPECPOSE_DEVICE_TINY=1)")
    p.add_argument("--started-at", type=float, default=None, help="epoch seconds the run began (the deadline counts from it)")
    p.add_argument("--install-seconds", type=float, default=0.0)
    a = p.parse_intermixed_args(argv)
    tiny = a.tiny or os.environ.get("KSPECPOSE_DEVICE_TINY", "") not in ("", "0")
    return run(a.out_dir, a.overrides, tiny, a.started_at or time.time(), a.install_seconds)


if __name__ == "__main__":
    sys.exit(main())
