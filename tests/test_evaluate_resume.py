"""``kspecpose evaluate``: a stopped run resumes from its journal, other settings start afresh, and ``workers=2``
gives the poses of one process."""

import csv

import pytest
import torch

from kspecpose.cli.main import main as kspecpose_main

SMALL = ["+template.templates.n_viewpoints=16", "+template.templates.n_inplane=12", "+template.templates.template_size=64",
         "template.cascade.crop_sizes=[96]", "template.cascade.spin_step_deg=90", "template.verify.crop_size=64",
         "template.cascade.retry_below=0", "template.cascade.tilt_deg=[]", "num_points=50"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume") / "data"
    rc = kspecpose_main(["generate", f"output_dir={root}", "split=test", "num_scenes=2", "images_per_scene=2", "width=128", "height=96",
                         "objects=[nut,housing]", "seed=3", "progress=false", "scene.distance_range=[120,200]"])
    assert rc == 0
    return root


@pytest.fixture
def one_thread(monkeypatch, tmp_path):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def evaluate(data, out, *extra):
    return kspecpose_main(["evaluate", "mode=template", "boxes=gt", f"data_root={data}", "split=test", "checkpoint_dir=null",
                           f"output_dir={out}", *SMALL, *extra])


def poses(out):
    with open(out / "results_bop19.csv") as f:
        rows = list(csv.DictReader(f))
    return [(r["scene_id"], r["im_id"], r["obj_id"], [float(v) for v in r["R"].split()], [float(v) for v in r["t"].split()]) for r in rows]


import kspecpose.evaluation.runner as runner  # noqa: E402

REAL_ESTIMATE = runner._estimate_image


def counting(monkeypatch, fail_after=None):
    """Counts the images estimated (not read back); with fail_after, stops the run at the next one."""
    real, calls = REAL_ESTIMATE, []

    def estimate(*a, **k):
        if fail_after is not None and len(calls) >= fail_after:
            raise RuntimeError("stopped")
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(runner, "_estimate_image", estimate)
    return calls


def test_a_stopped_evaluation_resumes_from_its_journal(data, tmp_path, monkeypatch, one_thread):
    calls = counting(monkeypatch)
    assert evaluate(data, tmp_path / "whole") == 0
    whole, n = poses(tmp_path / "whole"), len(calls)
    assert n >= 3 and not (tmp_path / "whole" / ".journal").exists()  # removed once the report is written
    # Stopped after two images: those two are on disk.
    counting(monkeypatch, fail_after=2)
    with pytest.raises(RuntimeError, match="stopped"):
        evaluate(data, tmp_path / "run")
    assert len(list((tmp_path / "run" / ".journal").glob("image_*.pt"))) == 2
    # The same command again estimates only the rest, and writes what the whole run wrote.
    calls = counting(monkeypatch)
    assert evaluate(data, tmp_path / "run") == 0
    assert len(calls) == n - 2
    assert poses(tmp_path / "run") == whole


def test_other_settings_or_resume_false_start_afresh(data, tmp_path, monkeypatch, one_thread):
    counting(monkeypatch, fail_after=2)
    with pytest.raises(RuntimeError, match="stopped"):
        evaluate(data, tmp_path / "run")
    calls = counting(monkeypatch)
    # Another estimate setting: the two journal entries are of other poses.
    assert evaluate(data, tmp_path / "run", "template.cascade.n_keep=1") == 0
    n = len(calls)
    counting(monkeypatch, fail_after=2)
    with pytest.raises(RuntimeError, match="stopped"):
        evaluate(data, tmp_path / "run")
    calls = counting(monkeypatch)
    assert evaluate(data, tmp_path / "run", "resume=false") == 0
    assert len(calls) == n
    # A setting of the scoring only (num_points) resumes.
    counting(monkeypatch, fail_after=1)
    with pytest.raises(RuntimeError, match="stopped"):
        evaluate(data, tmp_path / "run")
    calls = counting(monkeypatch)
    assert evaluate(data, tmp_path / "run", "num_points=60") == 0
    assert len(calls) == n - 1


def test_two_workers_give_the_poses_of_one_process(data, tmp_path, monkeypatch, one_thread):
    assert evaluate(data, tmp_path / "one") == 0
    # Two workers of one thread each (the parent's two threads split in two), as the one-thread run.
    torch.set_num_threads(2)
    assert evaluate(data, tmp_path / "two", "workers=2") == 0
    assert poses(tmp_path / "two") == poses(tmp_path / "one")
    assert not (tmp_path / "two" / ".journal").exists()


def test_workers_must_be_positive(data, tmp_path, one_thread):
    from kspecpose.evaluation.workers import run_workers

    with pytest.raises(ValueError, match="workers"):
        run_workers(print, None, None, [0], 0)


def failing_worker(payload, queue, threads):
    """A worker that estimates nothing and fails (spawned: module level)."""
    raise SystemExit(3)


def test_a_failed_worker_is_an_error_naming_it_and_the_journal(tmp_path):
    from kspecpose.evaluation.journal import EstimateJournal
    from kspecpose.evaluation.workers import WorkerError, run_workers

    journal = EstimateJournal(tmp_path / "journal", "x")
    with pytest.raises(WorkerError, match=r"kspecpose-evaluate-0 \(exit code 3\).*journal.*resume"):
        run_workers(failing_worker, None, journal, [0, 1], 1, progress=False, poll_s=0.05)


def test_a_journal_entry_of_another_image_is_estimated_again(tmp_path):
    from kspecpose.evaluation.journal import EstimateJournal
    from kspecpose.evaluation.runner import ImageEstimates

    j = EstimateJournal(tmp_path / "j", "x")
    j.put(0, ImageEstimates(scene_id=4, im_id=2, estimates=[], time_s=1.0))
    assert j.get(0, 4, 2).time_s == 1.0
    assert j.get(0, 4, 3) is None and j.get(0, 5, 2) is None


def test_an_output_dir_that_cannot_hold_the_journal_is_a_clear_error(data, tmp_path, capsys, one_thread):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert evaluate(data, blocker) == 2
    assert "journal" in capsys.readouterr().err
