"""Detector-box estimates are matched to GT instances as bop_toolkit's ``match_poses`` matches them."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from kspecpose.evaluation.runner import match_estimates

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
