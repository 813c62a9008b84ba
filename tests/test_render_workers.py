"""The GL renderer in forked DataLoader workers: no hang, also when the parent rendered first."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader, Dataset

from kspecpose.render import Renderer
from kspecpose.render.sample_meshes import box_model

K = torch.tensor([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])


class RenderDataset(Dataset):
    def __init__(self) -> None:
        self.renderer = Renderer(32, 32)
        self.model = box_model()

    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> torch.Tensor:
        t = torch.tensor([[0.5 * i, 0.0, 100.0]])
        out = self.renderer.render([self.model], [1], torch.eye(3)[None], t, K)
        return torch.stack([out.mask[0, 0].float(), out.edges[0, 0]])


def test_dataloader_workers_fork_after_parent_rendered():
    ds = RenderDataset()
    ref = torch.stack([ds[i] for i in range(len(ds))])  # the parent now holds a GL context
    loader = DataLoader(ds, batch_size=4, num_workers=2, multiprocessing_context="fork", timeout=120)
    got = torch.cat(list(loader))
    assert torch.equal(got, ref)
    # The parent's context was torn down before the fork and comes back on the next render.
    assert torch.equal(ds[3], ref[3])
    # A second epoch forks again.
    assert torch.equal(torch.cat(list(loader)), ref)
