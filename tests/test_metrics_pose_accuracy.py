import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from kspecpose.metrics import PoseAccuracy, PoseAccuracyResult, add, add_s
from tests.conftest import random_rotations


def _table(seed=0, n=80):
    g = torch.Generator().manual_seed(seed)
    pts = {1: torch.randn(n, 3, generator=g) * 20, 3: torch.randn(n, 3, generator=g) * 5}
    return pts, {1: 60.0, 3: 15.0}


def _batch(seed, B=6, ids=(1, 3)):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(B, g, torch.float32)
    t = torch.randn(B, 3, generator=g) * 10 + torch.tensor([0.0, 0.0, 500.0])
    dR = random_rotations(B, g, torch.float32)
    R_est = torch.where(torch.arange(B)[:, None, None] % 3 == 0, dR @ R, R)
    t_est = t + torch.randn(B, 3, generator=g) * torch.tensor([0.5, 3.0, 0.1])[torch.arange(B) % 3, None]
    obj = torch.tensor([ids[i % len(ids)] for i in range(B)])
    return R_est, t_est, R, t, obj


def _expected(batches, pts, diam, th_add=0.1, th_adds=0.01):
    rows = {k: [] for k in pts}
    for R_e, t_e, R, t, obj in batches:
        for i in range(len(obj)):
            o = int(obj[i])
            a = add(R_e[i : i + 1], t_e[i : i + 1], R[i : i + 1], t[i : i + 1], pts[o]).item()
            s = add_s(R_e[i : i + 1], t_e[i : i + 1], R[i : i + 1], t[i : i + 1], pts[o]).item()
            rows[o].append((a < th_add * diam[o], s < th_adds * diam[o], a))
    return rows


def test_pose_accuracy_per_object_rates_match_direct_computation():
    pts, diam = _table()
    m = PoseAccuracy(pts, diam)
    batches = [_batch(s) for s in range(3)]
    for b in batches:
        m.update(*b)
    res = m.compute()
    assert isinstance(res, PoseAccuracyResult)
    rows = _expected(batches, pts, diam)
    assert res.obj_ids.tolist() == [1, 3] and res.count.tolist() == [9, 9]
    for i, o in enumerate([1, 3]):
        assert res.add[i].item() == pytest.approx(sum(r[0] for r in rows[o]) / 9)
        assert res.add_s[i].item() == pytest.approx(sum(r[1] for r in rows[o]) / 9)
        assert res.add_mm[i].item() == pytest.approx(sum(r[2] for r in rows[o]) / 9, rel=1e-5)
    all_add = sum(r[0] for o in rows for r in rows[o]) / 18
    assert res.add_all.item() == pytest.approx(all_add)
    d = res.as_dict("val/")
    assert set(d) >= {"val/add", "val/add_s", "val/add/obj_01", "val/add_s/obj_03", "val/add_mm/obj_01"}
    assert all(isinstance(v, float) for v in d.values())


def test_pose_accuracy_exact_pose_and_thresholds():
    pts, diam = _table()
    m = PoseAccuracy(pts, diam, add_threshold=0.05, add_s_threshold=0.02)
    R = torch.eye(3)[None].repeat(2, 1, 1)
    t = torch.zeros(2, 3)
    # obj 1 (d=60): offset 2 mm -> ADD 2 < 3 ok, ADD-S <= 2 but not necessarily < 1.2; obj 1 again at GT
    m.update(R, t + torch.tensor([[2.0, 0, 0], [0, 0, 0]]), R, t, obj_id=1)
    res = m.compute()
    assert res.add.tolist() == [1.0] and res.count.tolist() == [2]
    assert res.add_mm.item() == pytest.approx(1.0)  # (2 + 0) / 2


def test_pose_accuracy_points_and_diameters_per_update():
    m = PoseAccuracy(obj_ids=[5])
    R = torch.eye(3)[None]
    pts = torch.randn(30, 3)
    m.update(R, torch.tensor([[1.0, 0, 0]]), R, torch.zeros(1, 3), 5, points=pts, diameter=torch.tensor([20.0]))
    assert m.compute().add.tolist() == [1.0]
    with pytest.raises(Exception, match="no diameter"):
        m.update(R, torch.zeros(1, 3), R, torch.zeros(1, 3), 5, points=pts)
    with pytest.raises(Exception, match="no points"):
        m.update(R, torch.zeros(1, 3), R, torch.zeros(1, 3), 5, diameter=20.0)


@pytest.mark.filterwarnings("ignore:The ``compute`` method")
def test_pose_accuracy_errors():
    pts, diam = _table()
    with pytest.raises(Exception, match="obj_ids"):
        PoseAccuracy()
    with pytest.raises(Exception, match=r"not in obj_ids"):
        PoseAccuracy(pts, diam, obj_ids=[1])
    m = PoseAccuracy(pts, diam)
    with pytest.raises(Exception, match="no poses"):
        m.compute()
    R = torch.eye(3)[None]
    with pytest.raises(Exception, match=r"obj_id \[2\]"):
        m.update(R, torch.zeros(1, 3), R, torch.zeros(1, 3), torch.tensor([2]))
    with pytest.raises(Exception, match="obj_id: expected shape"):
        m.update(R, torch.zeros(1, 3), R, torch.zeros(1, 3), torch.tensor([1, 3]))


@pytest.mark.filterwarnings("ignore:The ``compute`` method")
def test_pose_accuracy_reset_forward_and_merge():
    pts, diam = _table()
    whole, a, b = PoseAccuracy(pts, diam), PoseAccuracy(pts, diam), PoseAccuracy(pts, diam)
    b0, b1 = _batch(10), _batch(11)
    whole.update(*b0)
    whole.update(*b1)
    batch_value = a(*b0)  # forward: the batch's own result, and accumulated
    assert isinstance(batch_value, PoseAccuracyResult)
    b.update(*b1)
    a.merge_state(b)
    ra, rw = a.compute(), whole.compute()
    assert torch.equal(ra.add, rw.add) and torch.equal(ra.add_s, rw.add_s)
    a.reset()
    with pytest.raises(Exception, match="no poses"):
        a.compute()


class _ObjectStub:
    def __init__(self, d):
        self.diameter = d

    def sample_points(self, n, seed=0):
        return torch.randn(n, 3, generator=torch.Generator().manual_seed(seed)) * self.diameter / 4


def test_pose_accuracy_from_models():
    m = PoseAccuracy.from_models({2: _ObjectStub(40.0)}, num_points=50)
    R = torch.eye(3)[None]
    m.update(R, torch.tensor([[3.0, 0, 0]]), R, torch.zeros(1, 3), 2)
    res = m.compute()
    assert res.obj_ids.tolist() == [2] and res.add.tolist() == [1.0]  # 3 < 0.1 * 40


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, queue):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        pts, diam = _table()
        m = PoseAccuracy(pts, diam)
        m.update(*_batch(20 + rank))
        res = m.compute()  # synchronised across both processes
        queue.put((rank, res.count.tolist(), res.add.tolist(), res.add_s.tolist()))
    finally:
        dist.destroy_process_group()


def test_pose_accuracy_under_ddp_equals_single_process():
    pts, diam = _table()
    single = PoseAccuracy(pts, diam)
    single.update(*_batch(20))
    single.update(*_batch(21))
    ref = single.compute()
    # fork: the children need no fresh interpreter and imports (spawn costs ~20 s on two shared cores).
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    port = _free_port()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, queue)) for r in range(2)]
    for p in procs:
        p.start()
    try:
        results = [queue.get(timeout=60) for _ in range(2)]
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    assert all(p.exitcode == 0 for p in procs)
    for _, count, add_rate, adds_rate in results:
        assert count == ref.count.tolist()
        assert add_rate == pytest.approx(ref.add.tolist()) and adds_rate == pytest.approx(ref.add_s.tolist())
