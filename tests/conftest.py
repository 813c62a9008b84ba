import os

import pytest
import torch

# Two shared cores: one intra-op thread per test process keeps runs predictable.
torch.set_num_threads(int(os.environ.get("KSPECPOSE_TEST_THREADS", "1")))


def random_rotations(n: int, generator: torch.Generator | None = None, dtype=torch.float64) -> torch.Tensor:
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=1,
    ).reshape(n, 3, 3)


@pytest.fixture
def rng() -> torch.Generator:
    return torch.Generator().manual_seed(0)


@pytest.fixture
def K64() -> torch.Tensor:
    return torch.tensor([[[80.0, 0.0, 31.5], [0.0, 80.0, 31.5], [0.0, 0.0, 1.0]]])


def bracket_model(obj_id: int = 1, name: str = "bracket"):
    """The L-bracket of scripts/make_bracket.py (a part with no symmetry and a near half-turn look-alike)."""
    import importlib.util
    from pathlib import Path

    from kspecpose.objects import ObjectModel

    spec = importlib.util.spec_from_file_location("make_bracket", Path(__file__).resolve().parents[1] / "scripts" / "make_bracket.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return ObjectModel.from_trimesh(mod.bracket(), obj_id=obj_id, name=name)
