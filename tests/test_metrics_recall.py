import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kspecpose.metrics import AUCCurve, auc_curve, success_rate


def test_success_rate_is_strict_and_per_diameter():
    errors = torch.tensor([0.5, 1.0, 1.5, 9.9])
    diam = torch.tensor([10.0, 10.0, 10.0, 100.0])
    # thresholds 1, 1, 1, 10: the second error equals its threshold and fails (strict <, as BOP/PoseCNN).
    assert success_rate(errors, diam, 0.1).item() == pytest.approx(0.5)


def test_success_rate_errors():
    with pytest.raises(Exception, match="threshold_frac"):
        success_rate(torch.ones(2), 1.0, 0.0)
    with pytest.raises(Exception, match="non-empty"):
        success_rate(torch.ones(0), 1.0, 0.1)
    with pytest.raises(Exception, match="diameters"):
        success_rate(torch.ones(2), torch.tensor([1.0, -1.0]), 0.1)
    with pytest.raises(Exception, match="expected 2 values"):
        success_rate(torch.ones(2), torch.ones(3), 0.1)
    with pytest.raises(Exception, match="NaN"):
        success_rate(torch.tensor([float("nan")]), 1.0, 0.1)


def test_auc_hand_computed():
    res = auc_curve(torch.tensor([0.0, 5.0, 10.0, float("inf")]), 100.0, max_frac=0.1, steps=11)
    assert isinstance(res, AUCCurve)
    # per-pose areas 1, 0.5, 0, 0 -> 0.375
    assert res.auc.item() == pytest.approx(0.375)
    assert res.thresholds.shape == (11,) and res.accuracy.shape == (11,)
    assert res.accuracy[0].item() == 0.0  # nothing is below a zero threshold
    assert res.accuracy[-1].item() == pytest.approx(0.5)  # 10 == 0.1 * 100 is not below (strict)


def test_auc_rejects_bad_args():
    with pytest.raises(Exception, match="max_frac"):
        auc_curve(torch.ones(2), 1.0, max_frac=0.0)
    with pytest.raises(Exception, match="steps"):
        auc_curve(torch.ones(2), 1.0, steps=1)


@settings(max_examples=40, deadline=None)
@given(errs=st.lists(st.floats(0.0, 30.0), min_size=1, max_size=20), max_frac=st.floats(0.01, 0.3))
def test_auc_equals_integral_of_sampled_curve(errs, max_frac):
    e = torch.tensor(errs, dtype=torch.float64)
    res = auc_curve(e, 100.0, max_frac=max_frac, steps=4001)
    trap = torch.trapezoid(res.accuracy, res.thresholds) / max_frac
    assert 0.0 <= res.auc.item() <= 1.0
    assert res.auc.item() == pytest.approx(trap.item(), abs=2e-3)
    # success at max_frac bounds the area from above
    assert res.auc.item() <= success_rate(e, 100.0, max_frac).item() + 1e-12
