"""``configure_optimizers`` for the stage modules: Hydra ``_partial_`` optimiser and scheduler factories."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

OptimizerFactory = Callable[[Iterable[nn.Parameter]], torch.optim.Optimizer]
SchedulerFactory = Callable[[torch.optim.Optimizer], Any]


def build_optimizers(
    params: Iterable[nn.Parameter],
    optimizer: OptimizerFactory,
    scheduler: SchedulerFactory | None = None,
    interval: str = "epoch",
    monitor: str | None = None,
) -> Any:
    """What Lightning's ``configure_optimizers`` returns: the optimiser alone, or with its scheduler settings.

    Args:
        params: the parameters to optimise.
        optimizer: ``params -> Optimizer`` (e.g. ``functools.partial(torch.optim.AdamW, lr=1e-3)``).
        scheduler: ``optimizer -> LRScheduler`` or ``None``.
        interval: ``'epoch'`` or ``'step'``: when Lightning steps the scheduler.
        monitor: the logged metric a ``ReduceLROnPlateau`` scheduler watches.

    Example:
        >>> import functools
        >>> net = nn.Linear(2, 1)
        >>> out = build_optimizers(net.parameters(), functools.partial(torch.optim.SGD, lr=0.1),
        ...                        functools.partial(torch.optim.lr_scheduler.StepLR, step_size=1))
        >>> type(out["optimizer"]).__name__, out["lr_scheduler"]["interval"]
        ('SGD', 'epoch')
    """
    opt = optimizer(params)
    if scheduler is None:
        return opt
    sched: dict[str, Any] = {"scheduler": scheduler(opt), "interval": interval}
    if monitor:
        sched["monitor"] = monitor
    return {"optimizer": opt, "lr_scheduler": sched}


def net_optimizers(module: Any, monitor: str | None = None) -> Any:
    """:func:`build_optimizers` for a stage module that trains ``module.net``: its trainable parameters, its
    ``optimizer_factory`` (default ``AdamW(lr=1e-3, weight_decay=1e-4)``), ``scheduler_factory`` and
    ``hparams.scheduler_interval``."""
    import functools

    return build_optimizers(
        [p for p in module.net.parameters() if p.requires_grad],
        module.optimizer_factory or functools.partial(torch.optim.AdamW, lr=1e-3, weight_decay=1e-4),
        module.scheduler_factory,
        module.hparams.scheduler_interval,
        monitor,
    )


__all__ = ["OptimizerFactory", "SchedulerFactory", "build_optimizers", "net_optimizers"]
