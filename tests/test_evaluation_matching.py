"""Detector-box estimates are matched to GT instances as bop_toolkit's ``match_poses`` matches them."""

from __future__ import annotations

import csv
from types import SimpleNamespace

import pytest
import torch

from kspecpose.cli.main import main as kspecpose_main
from kspecpose.data.bop import BopDataset
from kspecpose.data.generate import generate_dataset
from kspecpose.evaluation.runner import evaluate_cascade, match_estimates

PTS = {1: torch.tensor([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0], [-10.0, -5.0, 3.0]]), 2: torch.zeros(1, 3)}
DIAM = {1: 30.0, 2: 30.0}
EYE = torch.eye(3)


def est(obj, score, t, R=EYE):
    return SimpleNamespace(obj_id=obj, score=score, R=R, t=torch.tensor(t))


def gts(*ts):
    t = torch.tensor(ts)
    return torch.ones(len(ts), dtype=torch.long), EYE.expand(len(ts), 3, 3), t


def test_a_false_positive_does_not_push_a_right_estimate_onto_another_instance():
    # Two instances 40 mm apart; a confident stray estimate lies nearer to A than B's own estimate is to A.
    ids, R, t = gts([0.0, 0.0, 500.0], [40.0, 0.0, 500.0])
    a, b = est(1, 0.6, [0.5, 0.0, 500.0]), est(1, 0.5, [40.0, 0.0, 500.5])
    stray = est(1, 0.9, [15.0, 0.0, 540.0])  # 1.4 diameters from A: on no part
    m = match_estimates([stray, a, b], ids, R, t, PTS, DIAM)
    # The nearest-centre rule gave A to the stray and B to a. Now the stray takes nothing and a takes A; b is the
    # third-best of an image with two instances, which BOP19 does not count.
    assert m == {0: a}


def test_only_as_many_estimates_as_instances_count():
    ids, R, t = gts([0.0, 0.0, 500.0])
    better, worse = est(1, 0.4, [0.0, 0.0, 500.0]), est(1, 0.8, [3.0, 0.0, 500.0])
    m = match_estimates([better, worse], ids, R, t, PTS, DIAM)
    assert m == {0: worse}  # BOP19: the best-scored one, not the most accurate one


def test_an_estimate_beyond_the_gate_takes_no_instance():
    ids, R, t = gts([0.0, 0.0, 500.0])
    assert match_estimates([est(1, 0.9, [0.0, 0.0, 520.0])], ids, R, t, PTS, DIAM) == {}  # 0.67 d off
    near = est(1, 0.9, [0.0, 0.0, 510.0])  # 0.33 d: within the gate, wrong at 0.1 d, still this instance's estimate
    assert match_estimates([near], ids, R, t, PTS, DIAM) == {0: near}


def test_instances_are_matched_per_object_and_the_counted_ones_follow_visibility():
    ids = torch.tensor([1, 1, 2])
    R, t = EYE.expand(3, 3, 3), torch.tensor([[0.0, 0.0, 500.0], [40.0, 0.0, 500.0], [0.0, 0.0, 500.0]])
    other = est(2, 0.99, [0.0, 0.0, 500.0])
    e0, e1 = est(1, 0.9, [0.0, 0.0, 500.0]), est(1, 0.8, [40.0, 0.0, 500.0])
    visib = torch.tensor([0.9, 0.05, 0.9])
    assert match_estimates([other, e0, e1], ids, R, t, PTS, DIAM, visib_fract=visib) == {0: e0, 2: other}
    m = match_estimates([other, e0, e1], ids, R, t, PTS, DIAM, visib_fract=visib, count_visib_fract=0.0)
    assert m == {0: e0, 1: e1, 2: other}


# ------------------------------------------------------------------ kspecpose evaluate mode=results
@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    generate_dataset(root, ["nut"], num_scenes=1, images_per_scene=2, params={"width": 96, "height": 72, "num_objects": [2, 2]}, progress=False)
    return root


def _write_results(path, ds, junk_score=None):
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for i in range(len(ds)):
        s = ds[i]
        rows = [(int(o), R, t, 0.8) for o, R, t in zip(s.obj_ids, s.R, s.t)]
        if junk_score is not None:  # an estimate 3 m behind the first part: on nothing
            rows.insert(0, (int(s.obj_ids[0]), s.R[0], s.t[0] + torch.tensor([0.0, 0.0, 3000.0]), junk_score))
        for o, R, t, sc in rows:
            lines.append(f"{s.scene_id},{s.im_id},{o},{sc},{' '.join(str(float(v)) for v in R.reshape(-1))},{' '.join(str(float(v)) for v in t)},0.5")
    path.write_text("\n".join(lines) + "\n")


def _score(split, tmp_path, junk_score):
    ds = BopDataset(split, "train")
    res = tmp_path / f"other_method_{junk_score}.csv"
    _write_results(res, ds, junk_score)
    out = tmp_path / f"eval_{junk_score}"
    rc = kspecpose_main(["evaluate", "mode=results", f"results={res}", f"data_root={split}", "split=train", "min_visib_fract=0",
                         "num_points=100", f"output_dir={out}"])
    assert rc == 0
    with open(out / "table.csv") as f:
        nut = next(r for r in csv.DictReader(f) if r["object"] == "nut")
    assert int(nut["instances"]) == sum(ds[i].num_instances for i in range(len(ds))) == 4
    with open(out / "results_bop19.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * len(ds) and all(abs(float(r["time"]) - 0.5) < 1e-6 for r in rows)  # the file's image time
    return nut


def test_mode_results_scores_a_results_file_like_a_live_run(split, tmp_path):
    # Every instance has its exact pose; a stray estimate scored below them is not among the top 2 of its image.
    nut = _score(split, tmp_path, junk_score=0.1)
    assert float(nut["ADD@0.1d"]) == pytest.approx(100.0) and float(nut["MSSD@0.1d"]) == pytest.approx(100.0)
    # Scored above them it is (BOP19 counts an image's n best-scored estimates of an object): it takes no instance,
    # and the right estimate it displaced is not counted, so each image loses one of its two.
    nut = _score(split, tmp_path, junk_score=0.99)
    assert float(nut["ADD@0.1d"]) == pytest.approx(50.0)


def test_mode_results_refuses_a_missing_or_malformed_file(split, tmp_path, capsys):
    assert kspecpose_main(["evaluate", "mode=results", f"data_root={split}", "split=train", f"output_dir={tmp_path}"]) == 2
    assert "results=PATH" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,3,0.9,1 0 0,0 0 500,1\n")
    assert kspecpose_main(["evaluate", "mode=results", f"results={bad}", f"data_root={split}", "split=train", f"output_dir={tmp_path}"]) == 2
    assert f"{bad}:2" in capsys.readouterr().err
    # A row must hold a pose: finite numbers, a rotation, an object of the dataset; the header the right columns.
    ok_R, ok_t = "1 0 0 0 1 0 0 0 1", "0 0 500"
    for row, message in [
        (f"0,0,3,nan,{ok_R},{ok_t},1", "must be finite"),
        (f"0,0,3,0.9,{ok_R},0 nan 500,1", "must be finite"),
        (f"0,0,3,0.9,2 0 0 0 2 0 0 0 2,{ok_t},1", "R is not a rotation"),
        (f"0,0,3,0.9,1 0 0 0 1 0 0 0 -1,{ok_t},1", "R is not a rotation"),  # a reflection
        (f"0,0,42,0.9,{ok_R},{ok_t},1", "obj_id [42]"),
    ]:
        bad.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n{row}\n")
        assert kspecpose_main(["evaluate", "mode=results", f"results={bad}", f"data_root={split}", "split=train", f"output_dir={tmp_path}"]) == 2
        err = capsys.readouterr().err
        assert str(bad) in err and message in err, (row, err)
    bad.write_text("scene_id;im_id;obj_id;score;R;t;time\n0;0;3;0.9;1 0 0 0 1 0 0 0 1;0 0 500;1\n")
    assert kspecpose_main(["evaluate", "mode=results", f"results={bad}", f"data_root={split}", "split=train", f"output_dir={tmp_path}"]) == 2
    assert "missing column(s) scene_id" in capsys.readouterr().err
    with pytest.raises(ValueError, match="boxes='detector'"):
        ds = BopDataset(split, "train")
        evaluate_cascade(_Replay(), ds, ds.models, boxes="gt")


class _Replay:
    def estimate_scene(self, scene):
        return []


def test_pose_under_any_id_script_counts_a_right_pose_under_the_wrong_id(split, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    ds = BopDataset(split, "train")
    res = tmp_path / "wrong_id.csv"
    _write_results(res, ds)
    text = res.read_text().replace(",3,0.8,", ",1,0.8,", 1)  # the first instance named as another part
    res.write_text(text)
    script = Path(__file__).resolve().parents[1] / "scripts" / "pose_under_any_id.py"
    out = subprocess.run([sys.executable, str(script), str(split), str(res), "--split", "train", "--min-visib", "0", "--points", "100"],
                         capture_output=True, text=True, check=True).stdout
    row = next(line for line in out.splitlines() if line.startswith("| nut"))
    instances, right, any_id = (float(c) for c in row.split("|")[2:5])
    assert instances == 4 and right == pytest.approx(75.0, abs=0.05) and any_id == pytest.approx(100.0, abs=0.05)


def test_score_reliability_script_counts_false_positives_as_wrong(split, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    ds = BopDataset(split, "train")
    res = tmp_path / "with_junk.csv"
    _write_results(res, ds, junk_score=0.1)  # 4 exact poses at 0.8, and one estimate on nothing per image at 0.1
    script = Path(__file__).resolve().parents[1] / "scripts" / "score_reliability.py"
    out = subprocess.run([sys.executable, str(script), str(split), str(res), "--split", "train", "--cuts", "0.05,0.5", "--points", "100"],
                         capture_output=True, text=True, check=True).stdout
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in out.splitlines() if line.startswith("| 0.")}
    n = sum(1 for i in range(len(ds)) for g in range(ds[i].num_instances) if float(ds[i].visib_fract[g]) >= 0.1)
    # Every instance gets its exact pose (4), and each image one stray (2); an image counts its n best-scored estimates,
    # n = its instances at least 10 % visible, so the n instances are recovered and nothing else is right.
    poses, precision, recall = (float(c.rstrip(" %")) for c in rows["0.05"][:3])
    assert poses == 3 * len(ds) and precision == pytest.approx(100 * n / (3 * len(ds)), abs=0.05) and recall == pytest.approx(100.0, abs=0.05)
    poses, precision, recall = (float(c.rstrip(" %")) for c in rows["0.50"][:3])
    assert poses == 2 * len(ds) and precision == pytest.approx(100 * n / (2 * len(ds)), abs=0.05) and recall == pytest.approx(100.0, abs=0.05)


def test_unmatched_instances_script_says_why(split, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    ds = BopDataset(split, "train")
    res = tmp_path / "junk_first.csv"
    _write_results(res, ds, junk_score=0.99)  # the stray outranks the right poses: each image loses one to the top-n rule
    script = Path(__file__).resolve().parents[1] / "scripts" / "unmatched_instances.py"
    out = subprocess.run([sys.executable, str(script), str(split), str(res), "--split", "train", "--min-visib", "0", "--points", "100",
                          "--compare", str(res)], capture_output=True, text=True, check=True).stdout
    counts = {line.split("|")[1].strip(): int(line.split("|")[2]) for line in out.splitlines() if line.startswith("| outside") or line.startswith("| no ")}
    # Each image counts its n best-scored estimates (with --min-visib 0, as kspecpose evaluate min_visib_fract=0: n is
    # every instance of the image); the stray takes one slot and no instance, so exactly one right pose per image is
    # left outside.
    assert counts == {"outside the n best-scored, right at 0.1 d": len(ds)}


def test_plot_paired_poses_script_draws_the_instances_a_run_lost(split, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    ds = BopDataset(split, "train")
    right, junk = tmp_path / "right.csv", tmp_path / "junk_first.csv"
    _write_results(right, ds)
    _write_results(junk, ds, junk_score=0.99)  # the stray outranks the right poses: each image loses one instance
    script = Path(__file__).resolve().parents[1] / "scripts" / "plot_paired_poses.py"
    out = tmp_path / "pairs.png"
    run = subprocess.run([sys.executable, str(script), str(split), "--splits", "train", "train", "--results", str(right), str(junk),
                          "--object", "nut", "--rows", "3", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert out.is_file() and "rows" in run.stdout
    # Nothing was lost from the right run to itself: a clear message, no picture.
    run = subprocess.run([sys.executable, str(script), str(split), "--splits", "train", "train", "--results", str(right), str(right),
                          "--out", str(tmp_path / "none.png")], capture_output=True, text=True)
    assert run.returncode != 0 and "no instance is 'lost'" in run.stderr
