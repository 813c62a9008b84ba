"""BudgetLR: the learning rate falls linearly to zero over the step or time budget, and refuses a scheduler beside it."""

import datetime

import pytest
import pytorch_lightning as pl
import torch
from torch import nn

from kspecpose.lit import BudgetLR, budget_lr_factor


class _Tiny(pl.LightningModule):
    def __init__(self, with_scheduler: bool = False) -> None:
        super().__init__()
        self.layer = nn.Linear(2, 1)
        self.with_scheduler = with_scheduler
        self.lrs: list[float] = []

    def training_step(self, batch, batch_idx):
        self.lrs.append(self.trainer.optimizers[0].param_groups[0]["lr"])
        return self.layer(batch[0]).pow(2).mean()

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(64, 2)), batch_size=4)

    def configure_optimizers(self):
        opt = torch.optim.SGD(self.parameters(), lr=0.5)
        if self.with_scheduler:
            return {"optimizer": opt, "lr_scheduler": torch.optim.lr_scheduler.StepLR(opt, 1)}
        return opt


def _trainer(**kw):
    return pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, **kw)


def test_factor_is_linear_to_final_with_an_optional_warmup():
    assert budget_lr_factor(0.25) == pytest.approx(0.75)
    assert budget_lr_factor(2.0) == pytest.approx(0.0) and budget_lr_factor(-1.0) == pytest.approx(1.0)
    assert budget_lr_factor(0.5, final=0.2) == pytest.approx(0.6)
    assert budget_lr_factor(0.02, warmup=0.1) == pytest.approx(0.2 * 0.98)


def test_rate_falls_over_the_step_budget():
    module = _Tiny()
    _trainer(max_steps=10, callbacks=[BudgetLR()]).fit(module)
    assert len(module.lrs) == 10
    assert module.lrs[0] == pytest.approx(0.5)
    assert module.lrs[5] == pytest.approx(0.25)
    assert all(a > b for a, b in zip(module.lrs, module.lrs[1:]))


def test_rate_follows_the_time_budget_when_it_ends_first(monkeypatch):
    # A fake clock: 1 s per call, so 100 s of max_time pass long before the 10 000 steps.
    clock = iter(float(i) for i in range(10**6))
    monkeypatch.setattr("pytorch_lightning.callbacks.timer.time.monotonic", lambda: next(clock))
    module = _Tiny()
    trainer = _trainer(max_steps=10_000, max_time=datetime.timedelta(seconds=100), callbacks=[BudgetLR()])
    trainer.fit(module)
    assert 3 < len(module.lrs) < 200
    assert module.lrs[-1] < 0.5 * module.lrs[0]


def test_refuses_a_scheduler_beside_it_and_a_run_without_budget():
    with pytest.raises(Exception, match="no scheduler"):
        _trainer(max_steps=3, callbacks=[BudgetLR()]).fit(_Tiny(with_scheduler=True))
    with pytest.raises(Exception, match="needs a budget"):
        _trainer(max_epochs=-1, callbacks=[BudgetLR()]).fit(_Tiny())
    with pytest.raises(Exception, match="warmup"):
        BudgetLR(warmup=1.5)


def test_base_rates_resume_from_the_checkpoint():
    cb = BudgetLR()
    cb.load_state_dict({"base_lrs": [0.1]})
    module = _Tiny()
    _trainer(max_steps=4, callbacks=[cb]).fit(module)
    assert module.lrs[0] == pytest.approx(0.1)
    assert cb.state_dict() == {"base_lrs": [0.1]}
