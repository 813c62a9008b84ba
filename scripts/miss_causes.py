"""Why the training-free cascade misses: the search (the right pose was never reached) or the verification
(it was reachable and scored below the wrong one).

    python scripts/miss_causes.py DATA_ROOT [--split test] [--max-images 80] [--object NAME] [--template.cascade.KEY=V ...]

For every GT instance at least ``--min-visib`` visible the cascade runs from its GT visible box (as ``kspecpose
evaluate mode=template boxes=gt``). A pose is a *miss* when its MSSD is at least ``--threshold`` of the diameter
(symmetry-aware, so exact look-alikes are not misses). For each miss, the GT pose is aligned by the cascade's own
last EdgeAlign stage (so it sits at the same kind of edge optimum as the answer) and verified the same way:

- **search**: the aligned truth verifies better than the answer, so a better search would have chosen it;
- **verification**: the answer verifies at least as well as the aligned truth, so no search helps: the score
  prefers the wrong pose (a look-alike that the edges at this resolution cannot tell apart, or a lit side that
  fades into the background);
- **alignment**: the aligned truth itself is off by the threshold (the edges pull the truth away).

Misses are also split by the answer's rotation error (> 30 deg: a look-alike flip or spin; below: depth or tilt).
Nothing is tuned by this script; it reads where the remaining error lies.
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
from tqdm.auto import tqdm

from kspecpose.coarse.hypotheses import pose_nms
from kspecpose.data.bop import BopDataset, resolve_obj_ids
from kspecpose.geometry import symmetry_transforms
from kspecpose.metrics import add_s, mssd, rotation_error_deg
from kspecpose.pipeline import PoseEstimator


def parse_overrides(items: list[str]) -> dict:
    """``template.cascade.n_hypotheses=8`` -> ``{"cascade": {"n_hypotheses": 8}}`` (values as YAML scalars)."""
    import yaml

    out: dict = {}
    for it in items:
        key, _, val = it.partition("=")
        parts = key.split(".")
        if parts[0] == "template":
            parts = parts[1:]
        if len(parts) != 2:
            raise SystemExit(f"override {it!r}: expected template.GROUP.KEY=VALUE")
        out.setdefault(parts[0], {})[parts[1]] = yaml.safe_load(val)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-images", type=int, default=80)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--min-box", type=float, default=0.0, help="only instances whose visible box is at least this many px")
    ap.add_argument("--object", default=None, help="only this obj_id or name")
    ap.add_argument("--threshold", type=float, default=0.1, help="miss threshold, fraction of the diameter")
    ap.add_argument("--metric", choices=("mssd", "adds"), default="mssd",
                    help="what a miss is: MSSD (symmetry-aware, the default) or ADD-S (BOP ADI: look-alike spins and flips are not misses)")
    ap.add_argument("--rank-depth", type=int, default=600, help="template matches read to find the truth's rank")
    ap.add_argument("overrides", nargs="*", help="template.GROUP.KEY=VALUE settings of the cascade")
    a = ap.parse_args()
    ds = BopDataset(a.data_root, a.split)
    models = ds.models
    only = resolve_obj_ids([a.object], ds.root / "models")[0] if a.object else None
    est = PoseEstimator(models, rough="template", template=parse_overrides(a.overrides))
    cascade = est.rough
    points = {i: m.sample_points(500, seed=0) for i, m in models.items()}
    syms = {i: symmetry_transforms(m.symmetries or {}, 10.0) for i, m in models.items()}
    causes: Counter = Counter()
    lost: Counter = Counter()
    ranks: list[tuple[int, int]] = []
    by_obj: dict[str, Counter] = {}
    n_inst = 0
    gaps = []
    for idx in tqdm(range(min(len(ds), a.max_images)), desc="miss causes"):
        sc = ds[idx]
        keep = [g for g in range(sc.num_instances) if int(sc.obj_ids[g]) in models and float(sc.visib_fract[g]) >= a.min_visib
                and (only is None or int(sc.obj_ids[g]) == only)
                and float((sc.bbox_visib[g, 2:] - sc.bbox_visib[g, :2]).max()) >= a.min_box]
        if not keep:
            continue
        n = len(keep)
        b, ids = sc.bbox_visib[keep].float(), sc.obj_ids[keep]
        x = sc.image[None].expand(n, -1, -1, -1)
        K = sc.K[None].expand(n, 3, 3).float()
        res = cascade(x, K, b, ids, exact_boxes=True)
        view = cascade.verifier.view(x, K, b)
        # Where the search lost the truth: the template hypotheses, and the same after the coarse alignment.
        h_owner, h_R, h_t = cascade._hypotheses(x, K, b, ids, view, exact_boxes=True)
        c_R, c_t = cascade._align(cascade.coarse, x, K, b, ids, h_R, h_t, h_owner, limit=False)
        R_gt, t_gt = sc.R[keep].float(), sc.t[keep].float()
        owner = torch.arange(n)
        R_al, t_al = cascade._align(cascade.fine[-1] if cascade.fine else cascade.coarse, x, K, b, ids, R_gt, t_gt, owner)
        v_ans = res.verification.raw
        v_gt = cascade.verifier(view, owner, ids, R_al, t_al).raw
        for j in range(n):
            oid = int(ids[j])
            m = models[oid]
            sR, st = syms[oid]

            def err(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                # (N,) MSSD (or ADD-S) of N poses of this instance, in diameters.
                N = R.shape[0]
                if a.metric == "adds":
                    return add_s(R.float(), t.float(), R_gt[j : j + 1].expand(N, 3, 3), t_gt[j : j + 1].expand(N, 3), points[oid]) / m.diameter
                return mssd(R.float(), t.float(), R_gt[j : j + 1].expand(N, 3, 3), t_gt[j : j + 1].expand(N, 3), points[oid], sR, st) / m.diameter

            e = float(err(res.R[j : j + 1], res.t[j : j + 1]))
            n_inst += 1
            name = getattr(m, "name", str(oid))
            c = by_obj.setdefault(name, Counter())
            c["instances"] += 1
            if e < a.threshold:
                c["right"] += 1
                continue
            e_al = float(err(R_al[j : j + 1], t_al[j : j + 1]))
            rot = float(rotation_error_deg(res.R[j : j + 1].float(), R_gt[j : j + 1]))
            kind = "flip" if rot > 30 else "near"
            rows = (h_owner == j).nonzero().flatten()
            e_tpl = err(h_R[rows], h_t[rows]).min()
            e_crs = err(c_R[rows], c_t[rows]).min()
            if float(e_tpl) >= 0.3:
                # How deep in the template ranking the truth's neighbourhood lies: among all matches, and among
                # the distinct ones the pose NMS would keep.
                mm = cascade.matcher.match(x[j : j + 1], b[j : j + 1], K[j : j + 1], ids[j : j + 1], k=int(a.rank_depth), search=False)
                e_all = err(mm.R[0], mm.t[0])
                near = (e_all < 0.3).nonzero().flatten()
                sel = pose_nms(mm.R[0], mm.scores[0], m.symmetries, float(cascade.settings.nms_deg), 1000)
                near_sel = (e_all[sel] < 0.3).nonzero().flatten()
                ranks.append((int(near[0]) + 1 if near.numel() else -1, int(near_sel[0]) + 1 if near_sel.numel() else -1))
            stage = "no template near" if float(e_tpl) >= 0.3 else ("coarse align" if float(e_crs) >= a.threshold else "kept/fine")
            lost[stage] += 1
            if e_al >= a.threshold:
                cause = "alignment"
            elif float(v_gt[j]) > float(v_ans[j]):
                cause = "search"
            else:
                cause = "verification"
            gaps.append(float(v_ans[j] - v_gt[j]))
            causes[(cause, kind)] += 1
            c[cause] += 1
    misses = sum(causes.values())
    print(f"\n{n_inst} instances, {misses} misses by {a.metric.upper()} >= {a.threshold} d\n")
    print("| cause | rotation > 30° (flip, spin) | rotation <= 30° (depth, tilt) | all |\n|---|---|---|---|")
    for cause in ("search", "verification", "alignment"):
        f, nr = causes[(cause, "flip")], causes[(cause, "near")]
        print(f"| {cause} | {f} | {nr} | {f + nr} ({100.0 * (f + nr) / max(misses, 1):.0f} %) |")
    print("\n| object | instances | right | search | verification | alignment |\n|---|---|---|---|---|---|")
    for name, c in sorted(by_obj.items()):
        print(f"| {name} | {c['instances']} | {c['right']} | {c['search']} | {c['verification']} | {c['alignment']} |")
    print("\nwhere the search lost it (misses): the best of the template hypotheses >= 0.3 d from the truth:",
          f"{lost['no template near']}; a template within 0.3 d but none within {a.threshold} d after the coarse alignment:",
          f"{lost['coarse align']}; one within {a.threshold} d after it, lost at the keep or the fine stages: {lost['kept/fine']}")
    if ranks:
        print(f"\nwhere no template hypothesis was near (within 0.3 d): rank of the first template near the truth among the "
              f"{a.rank_depth} best matches, and among the distinct ones (pose NMS), -1 = none:")
        print("  all:", sorted(r[0] for r in ranks))
        print("  distinct:", sorted(r[1] for r in ranks))
    if gaps:
        g = torch.tensor(gaps)
        q = torch.quantile(g, torch.tensor([0.1, 0.5, 0.9])).tolist()
        print(f"\nanswer minus aligned truth, raw verification, over the misses: 10 % {q[0]:+.3f}, median {q[1]:+.3f}, 90 % {q[2]:+.3f}")


if __name__ == "__main__":
    main()
