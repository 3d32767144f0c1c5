"""Fast vs faithful deformer on the same points: time, converged fraction and error of the
recovered canonical points (issue 12).

    python benchmarks/bench_deformer.py [--points 2000] [--frames 2] [--subject S]

The truth: canonical points near the subject-shaped body (vertices of every part plus a normal
offset of up to ±2 cm, as clothes) under the poses of the subject's registrations.  Both
deformers' fields are fitted to the body model's weights (``template_weight_fn``); each path
then recovers the canonical points from their deformed positions *under its own field* (so the
error measures the search, not how well a field fits the body's weights — that is reported
separately as the weight error):

* faithful — X-Avatar's: the MLP skinning field (128 × 5), part-aware init sets (each point
  from every bone of its part's group), 50 Broyden steps; the best candidate is the *closest to
  the truth* (an oracle: a real search can only do worse by choosing another);
* fast — the quick preset's: the voxel skinning field with pre-blended transforms, one start
  per point from its nearest registration vertex's weights (``starts_from_weights``), the
  part-aware set only where that does not converge, 30 Broyden steps;
* voxel+part — the two levers apart: the voxel field with the faithful part-aware init sets.

Reported per path: seconds, converged fraction (a candidate within the Broyden tolerance),
mean and p95 error (mm) of the recovered canonical point, fraction recovered within 1 mm, and
the fields' mean weight error against the truth.  Writes benchmarks/results/deformer.json.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xavatar.body.parts import PartLabel
from xavatar.data.subject_body import open_subject_body
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import Subject
from xavatar.model.avatar import XAvatar, _part_boxes
from xavatar.model.config import ModelConfig
from xavatar.model.deformer import ForwardDeformer
from xavatar.model.skinning import MLPSkinningField, VoxelSkinningField
from xavatar.train.data import load_frames
from xavatar.train.init import template_weight_fn


def truth(body, frames, points: int, rng) -> dict:
    """Canonical points (N, 3), labels (N,), weights (N, J); deformed (B, N, 3)."""
    v = body.canonical_vertices.detach()
    labels = body.part_labels
    normals = torch.from_numpy(np.asarray(_canonical_mesh(body).vertex_normals, np.float32))
    # every part represented: a fixed share of hand and face vertices, the rest from the body
    share = {PartLabel.BODY: 0.5, PartLabel.FACE: 0.1, PartLabel.EYES_MOUTH: 0.05,
             PartLabel.LEFT_HAND: 0.175, PartLabel.RIGHT_HAND: 0.175}  # fmt: skip
    idx = np.concatenate([rng.choice(np.flatnonzero(labels.numpy() == lab), int(points * s))
                          for lab, s in share.items()])  # fmt: skip
    offset = torch.from_numpy(rng.uniform(-0.02, 0.02, (len(idx), 1)).astype(np.float32))
    # hands and face: thin parts, a smaller offset (a glove, not a coat)
    thin = labels[idx] != PartLabel.BODY
    offset[thin] *= 0.25
    xc = v[idx] + offset * normals[idx]
    tfs = torch.stack([f.tfs for f in frames])
    return {"xc": xc, "labels": labels[idx], "weights": template_weight_fn(body)(xc), "tfs": tfs,
            "trees": [f.reg_tree for f in frames]}  # fmt: skip


def _canonical_mesh(body):
    import trimesh

    return trimesh.Trimesh(body.canonical_vertices.detach().numpy(), body.faces.numpy(),
                           process=False)  # fmt: skip


def fit_mlp(field: MLPSkinningField, body, steps: int, rng) -> None:
    """The faithful field regressed on the body's weights near the canonical body."""
    weight_fn = template_weight_fn(body)
    v = body.canonical_vertices.detach().numpy()
    opt = torch.optim.Adam(field.parameters(), lr=1e-3)
    for step in range(steps):
        x = v[rng.integers(0, len(v), 4000)] + rng.normal(0, 0.02, (4000, 3))
        x = torch.from_numpy(x.astype(np.float32))
        loss = torch.nn.functional.mse_loss(field(x), weight_fn(x))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step in (0, steps - 1):
            print(f"  mlp skinning fit step {step}: mse {loss.item():.2e}")


def oracle_pick(cand, conv, xc_true):
    """The converged candidate closest to the truth per point: (B, n, 3), converged (B, n)."""
    err = (cand - xc_true[None, :, None]).norm(dim=-1)
    err = torch.where(conv, err, torch.full_like(err, float("inf")))
    best = err.argmin(-1)
    pick = torch.gather(cand, 2, best[..., None, None].expand(-1, -1, 1, 3))[:, :, 0]
    return pick, conv.any(-1)


def deformed(deformer, t) -> torch.Tensor:
    """The truth's deformed points (B, N, 3) under ``deformer``'s own skinning field."""
    b = t["tfs"].shape[0]
    return deformer.forward_skinning(t["xc"][None].expand(b, -1, -1), t["tfs"])


def run_faithful(deformer, body, t) -> tuple[torch.Tensor, torch.Tensor, float]:
    xd, tfs = deformed(deformer, t), t["tfs"]
    b, n, _ = xd.shape
    xc = xd.new_zeros(b, n, 3)
    ok = torch.zeros(b, n, dtype=torch.bool)
    start = time.perf_counter()
    for g, idx in XAvatar._init_groups(torch.arange(n), t["labels"]).items():
        cand, conv, _ = deformer.search(xd[:, idx], tfs, body.bone_groups[g])
        xc[:, idx], ok[:, idx] = oracle_pick(cand, conv, t["xc"][idx])
    return xc, ok, time.perf_counter() - start


def run_fast(deformer, body, t) -> tuple[torch.Tensor, torch.Tensor, float, float]:
    xd, tfs = deformed(deformer, t), t["tfs"]
    b, n, _ = xd.shape
    vertex_weights = body.skinning_weights.detach()
    start = time.perf_counter()  # the anchors' KD-tree lookup included (its tree is the frame's)
    anchors = torch.from_numpy(np.stack([tree.query(xd[i].numpy())[1]
                                         for i, tree in enumerate(t["trees"])]))  # fmt: skip
    starts = deformer.starts_from_weights(xd, tfs, vertex_weights[anchors])
    cand, conv, _ = deformer.search_from(xd, tfs, starts[:, :, None])
    xc, ok = cand[:, :, 0], conv[:, :, 0]
    todo = (~ok).any(0).nonzero().squeeze(-1)
    for g, idx in XAvatar._init_groups(todo, t["labels"]).items():
        cand, conv, _ = deformer.search(xd[:, idx], tfs, body.bone_groups[g])
        xc[:, idx], ok[:, idx] = oracle_pick(cand, conv, t["xc"][idx])
    return xc, ok, time.perf_counter() - start, todo.numel() / n


def summary(name, xc, ok, seconds, t, field) -> dict:
    err = (xc - t["xc"][None]).norm(dim=-1) * 1000
    err = torch.where(ok, err, torch.full_like(err, float("nan")))
    finite = err[ok]
    with torch.no_grad():
        werr = (field(t["xc"]) - t["weights"]).abs().sum(-1).mean()
    out = {"seconds": seconds, "converged": float(ok.float().mean()),
           "error_mean_mm": float(finite.mean()), "error_p95_mm": float(finite.quantile(0.95)),
           "recovered_1mm": float((err < 1.0).float().mean()),
           "weight_error_l1": float(werr)}  # fmt: skip
    print(f"{name:9s} {seconds:7.2f} s  converged {out['converged']:.4f}  error mean "
          f"{out['error_mean_mm']:.3f} mm, p95 {out['error_p95_mm']:.3f} mm  within 1 mm "
          f"{out['recovered_1mm']:.4f}  weight L1 {out['weight_error_l1']:.4f}")  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=2000, help="canonical points per frame")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--mlp-steps", type=int, default=1500, help="fit of the faithful field")
    ap.add_argument("--subject", type=Path, default=None, help="default: a small synthetic one")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "deformer.json")  # fmt: skip
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.subject
        if root is None:
            root = Path(tmp) / "subject"
            synthesize_subject(root, SynthConfig(train_takes=1, test_takes=1, frames=4,
                                                 test_frames=2))  # fmt: skip
        subject = Subject.open(root)
        body = open_subject_body(subject, None, None)
        frames = load_frames(subject, "train", body)
        frames = [frames[i] for i in np.linspace(0, len(frames) - 1, args.frames).astype(int)]
    t = truth(body, frames, args.points, rng)
    paper, quick = ModelConfig(), ModelConfig(skinning="voxel")
    mlp = MLPSkinningField(body.parents, paper.skin_width, paper.skin_depth)
    fit_mlp(mlp, body, args.mlp_steps, rng)
    voxel = VoxelSkinningField(body.parents, _part_boxes(body, quick))
    voxel.fit_to(template_weight_fn(body))
    faithful = ForwardDeformer(mlp, paper.broyden_steps, paper.broyden_tolerance)
    fast = ForwardDeformer(voxel, 30, quick.broyden_tolerance)
    n = t["tfs"].shape[0] * t["xc"].shape[0]
    print(f"{n} deformed points ({args.frames} frames × {t['xc'].shape[0]})")
    with torch.no_grad():
        xc_a, ok_a, s_a = run_faithful(faithful, body, t)
        xc_b, ok_b, s_b, fallback = run_fast(fast, body, t)
        xc_c, ok_c, s_c = run_faithful(fast, body, t)  # the two levers apart
    report = {"torch": torch.__version__, "threads": torch.get_num_threads(), "points": n,
              "faithful": summary("faithful", xc_a, ok_a, s_a, t, mlp),
              "fast": summary("fast", xc_b, ok_b, s_b, t, voxel),
              "voxel_part_aware": summary("voxel+part", xc_c, ok_c, s_c, t, voxel)}  # fmt: skip
    report["fast"]["fallback_fraction"] = fallback
    report["time_ratio"] = s_a / s_b
    report["time_ratio_voxel_part_aware"] = s_a / s_c
    report["note"] = ("same points, same run; faithful = MLP skinning + part-aware init "
                      "sets, 50 Broyden steps, oracle choice among candidates; fast = voxel "
                      "skinning, registration starts (part-aware set only where they fail), "
                      "30 steps")  # fmt: skip
    print(f"fast / faithful: {report['time_ratio']:.1f}x faster; {fallback:.1%} of points "
          "fell back to the part-aware set")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
