"""A discrete search over finger curls against a scan's hand region.

Landmark detectors are least reliable on fingers (MediaPipe's fingertips on curled hands are
often several centimetres off in every view alike), and the continuous fit then settles in
the basin those landmarks choose: measured on synthetic scans, fingers fitted straight along a
thigh where the scan shows a fist, fingertips 8–10 cm off while every fitted vertex sat within
5 mm of *some* scan surface.  Gradient steps do not cross that barrier, a few evaluations do:
for each finger, a handful of curls (flexion of its three bones towards the palm) are tried and
the one whose hand best matches the scan around it — a truncated two-way Chamfer distance —
is kept; the continuous stages then refine from there.

Everything is derived from the body model's rest skeleton (finger chains, palm normals,
flexion axes), so it works for any backend whose hand bone groups end in three-bone fingers
(Anny, SMPL-X).
"""

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from xavatar.body.base import BodyModel
from xavatar.body.pose import bone_fields
from xavatar.fitting.fit import box_around, in_box

#: Anatomical flexion ranges (rad) of a finger's three joints (proximal → distal), and the
#: thumb's, which bends far less towards the palm.
FINGER_RANGE = (1.4, 1.6, 1.1)
THUMB_RANGE = (0.6, 0.6, 0.5)
#: Curl levels tried per finger (fractions of the range), besides the current fit.
CURL_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


@dataclass
class Finger:
    """bones (3,) proximal → distal; axes (3, 3) unit flexion axes (rest frame; a positive
    angle bends towards the palm); limits (3,) radians."""

    bones: np.ndarray
    axes: np.ndarray
    limits: np.ndarray


def finger_chains(body: BodyModel) -> dict[str, list[Finger]]:
    """{"left_hand" | "right_hand": its fingers, thumb first} from the rest skeleton.

    The fingers are the three-bone chains ending at the leaves of each hand bone group; the
    thumb is the chain pointing farthest from the others' mean direction; the palm normal is
    (pinky − index) × (middle − wrist), mirrored for the right hand."""
    fields = bone_fields(body)
    parents = list(body.parents)
    with torch.no_grad():
        rest = body.canonical().joints[0].numpy().astype(np.float64)
    out = {}
    for side in ("left_hand", "right_hand"):
        group = [int(j) for j in fields[f"{side}_pose"]]
        members = set(group)
        leaves = [j for j in group if not any(parents[c] == j for c in members)]
        chains = []
        for leaf in leaves:
            chain = [leaf]
            while len(chain) < 3 and parents[chain[-1]] in members:
                chain.append(parents[chain[-1]])
            if len(chain) == 3:
                chains.append(chain[::-1])
        if len(chains) != 5:
            continue  # not a five-finger hand: no search
        wrist = rest[parents[group[0]]]
        dirs = np.stack([_unit(rest[c[2]] - rest[c[0]]) for c in chains])
        mean = _unit(dirs.mean(0))
        thumb = int(np.argmin(dirs @ mean))
        others = [i for i in range(5) if i != thumb]
        base = rest[chains[thumb][0]]
        others.sort(key=lambda i: np.linalg.norm(rest[chains[i][0]] - base))
        index, middle, pinky = (rest[chains[i][0]] for i in (others[0], others[1], others[3]))
        palm = _unit(np.cross(pinky - index, middle - wrist))
        palm = palm if side == "left_hand" else -palm
        fingers = []
        for i in [thumb, *others]:
            c = chains[i]
            axes = []
            for k, j in enumerate(c):
                tip = rest[c[k + 1]] if k < 2 else 2 * rest[j] - rest[c[k - 1]]
                axes.append(_unit(np.cross(_unit(tip - rest[j]), palm)))
            limits = THUMB_RANGE if i == thumb else FINGER_RANGE
            fingers.append(Finger(np.array(c), np.stack(axes), np.array(limits)))
        out[side] = fingers
    return out


def _chamfer(hand_v: np.ndarray, fixed_v: np.ndarray, scan_pts: np.ndarray, tree_s: cKDTree,
             truncate: float) -> float:  # fmt: skip
    """Truncated two-way Chamfer (m²): scan points to the nearest of hand + fixed vertices,
    hand vertices to the nearest scan point."""
    body = np.concatenate([hand_v, fixed_v]) if len(fixed_v) else hand_v
    d_s, _ = cKDTree(body).query(scan_pts)
    d_h, _ = tree_s.query(hand_v)
    t2 = truncate * truncate
    return float(np.minimum(d_s**2, t2).mean() + np.minimum(d_h**2, t2).mean())


def search_finger_curls(
    fitter,
    rotations: Tensor,
    transl: Tensor,
    expression: Tensor,
    shape_offset: Tensor | None,
    scan_points: np.ndarray,
    fingers: dict[str, list[Finger]],
    margin: float = 0.08,
    truncate: float = 0.03,
    passes: int = 2,
) -> tuple[Tensor, dict]:
    """Coordinate descent over each finger's curl for one frame.

    rotations (1, J, 3) of the current fit (rest-frame axis-angle), transl (1, 3), expression
    (1, E), shape_offset (S,) or None; scan_points (N, 3) → (new rotations (1, J, 3), report
    {hand: [chosen level per finger, −1 = kept the fit], "chamfer_mm": before/after}).

    Per hand, the scan points within ``margin`` of the fitted hand's box are the target; body
    vertices of other parts in that box stay fixed (a thigh next to a fist explains its own
    points).  Each finger in turn takes the curl level (or keeps its fitted rotations) with
    the lowest truncated Chamfer; ``passes`` sweeps over the fingers."""
    rot = rotations.detach().clone()
    report: dict = {}
    with torch.no_grad():
        v_all, _ = fitter.poser(rot, transl, expression, shape_offset)
    v_all = v_all[0].numpy().astype(np.float64)
    for side, hand in fitter.hand_vertices.items():
        if side not in fingers or not len(hand):
            continue
        box = box_around(v_all[hand.numpy()], margin)
        scan_pts = scan_points[in_box(scan_points, box)]
        if len(scan_pts) < 20:
            continue
        tree_s = cKDTree(scan_pts)
        others = in_box(v_all, box)
        others[hand.numpy()] = False
        fixed = v_all[others]

        def energy(r: Tensor, hand=hand, fixed=fixed, scan_pts=scan_pts, tree_s=tree_s) -> float:
            with torch.no_grad():
                v, _ = fitter.poser(r, transl, expression, shape_offset, hand)
            return _chamfer(v[0].numpy().astype(np.float64), fixed, scan_pts, tree_s, truncate)

        best = energy(rot)
        start = best
        chosen = [-1] * len(fingers[side])
        for _ in range(passes):
            changed = False
            for f, finger in enumerate(fingers[side]):
                kept = rot[0, finger.bones].clone()
                best_rot = kept
                for level, curl in enumerate(CURL_LEVELS):
                    trial = torch.from_numpy(finger.axes * (finger.limits * curl)[:, None])
                    rot[0, finger.bones] = trial.to(rot)
                    e = energy(rot)
                    if e < best - 1e-9:
                        best, best_rot = e, rot[0, finger.bones].clone()
                        chosen[f], changed = level, True
                rot[0, finger.bones] = best_rot
            if not changed:
                break
        report[side] = {"levels": chosen,
                        "chamfer_mm": [round(float(np.sqrt(start)) * 1000, 2),
                                       round(float(np.sqrt(best)) * 1000, 2)]}  # fmt: skip
    return rot, report
