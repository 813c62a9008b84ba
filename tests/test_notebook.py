import os
from pathlib import Path

import nbformat
import torch
import trimesh
from nbclient import NotebookClient

from kspecpose.evaluation import instance_errors, write_report
from kspecpose.objects import ObjectModel

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "ablation.ipynb"


def _fake_run(out, offset_frac):
    m = ObjectModel.from_trimesh(trimesh.creation.box((40.0, 40.0, 40.0)), obj_id=1, name="cube")
    I = 6
    R = torch.eye(3).expand(I, 3, 3)
    t = torch.tensor([[0.0, 0.0, 400.0]]).expand(I, 3)
    off = torch.linspace(0, 2 * offset_frac * m.diameter, I)
    t_iters = torch.stack([t + torch.stack([off / (k + 1), torch.zeros(I), torch.zeros(I)], 1) for k in range(3)])
    e = instance_errors(m, R.expand(3, I, 3, 3), t_iters, R, t, torch.eye(3) * 500 + torch.tensor([[0, 0, 320.0], [0, 0, 240.0], [0, 0, -499.0]]), points=m.sample_points(200))
    write_report(out, {1: e}, {1: "cube"})


def test_ablation_notebook_executes_on_tiny_csvs(tmp_path):
    eval_dir = tmp_path / "eval"
    for name, frac in [("refine_cosine", 0.1), ("refine_l1", 0.15), ("refine_no_flow", 0.2), ("cascade", 0.1)]:
        _fake_run(eval_dir / name, frac)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    env = {"KSPECPOSE_EVAL_DIR": str(eval_dir), "KSPECPOSE_FIG_DIR": str(tmp_path / "figs")}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        NotebookClient(nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    figs = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert figs == ["ablation_heads.png", "ablation_loss.png", "accuracy_curves.png", "iterations.png", "table1.png"]
