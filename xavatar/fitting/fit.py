"""Staged fitting of a body model to 3D landmarks and, optionally, to a scan surface.

The library behind ``xavatar register`` and the joint-position IK of ``xavatar motion import``
(any "body to 3D points" fit): the stages of seed Tab. 5 / smplify-x in spirit — global
orientation + translation, + body pose, + shape, + scan surface, hands, face + expression —
each a :class:`Stage` naming what is free, which landmark groups count and the weights of the
priors.  Every stage minimises (L-BFGS or Adam)

    E = Σ_g λ_g Σ_l∈g c_l ρ(‖x_l − y_l‖) / Σ c        landmark terms, GMoF ρ with σ (cm units)
      + λ_s2m ρ((s − v)·n_v) + λ_m2s ρ((v − q)·n_q)    scan → body and body → scan, point-to-plane
      + λ_pose ‖θ_body‖² + λ_hand ‖θ_hands‖² + λ_expr ‖ψ‖² + λ_jaw ‖θ_jaw‖² + λ_shape ‖Δβ‖²
      + λ_pen E_penetration                           vertices inside other parts' capsules
      + λ_hand Σ_hands ρ(‖s − v‖) both ways           Chamfer around each hand (no match limit)
      + λ_t ‖Δᵏx‖² + λ_tr ‖Δᵏ⁻¹ω · lever‖²            a batch that is a sequence of frames:
                                                      differences of order k over time

with the fast :class:`~xavatar.fitting.poser.Poser` (rotations relative to the rest skeleton,
so ‖θ‖² pulls towards straight limbs and flat hands).  Priors need no gated files.
"""

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from xavatar.body.base import BodyModel
from xavatar.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle
from xavatar.body.parts import PartLabel
from xavatar.body.pose import bone_fields
from xavatar.fitting.landmarks import LandmarkRegressor
from xavatar.fitting.poser import Poser

#: Empty (body → scan, scan → body) pairs: a stage without point-to-plane terms.
_NO_PAIRS = ((np.empty(0, int), np.empty(0, int)),) * 2
#: What a stage can free: rotation groups (by BodyParams field), translation, expression, shape.
FREE = ("global", "transl", "body", "left_hand", "right_hand", "jaw", "eyes", "expression",
        "shape")  # fmt: skip
_FIELD_OF = {"global": "global_orient", "body": "body_pose", "left_hand": "left_hand_pose",
             "right_hand": "right_hand_pose", "jaw": "jaw_pose", "eyes": "eye_pose"}  # fmt: skip


@dataclass
class Stage:
    """One fitting stage.  Weights multiply squared centimetres (landmarks, surfaces) or
    squared radians (priors)."""

    name: str
    free: tuple[str, ...]
    iterations: int
    lr: float = 0.02
    landmarks: dict[str, float] = field(default_factory=dict)
    """landmark group → weight (groups: the ``groups`` given to :func:`fit_stages`)."""
    scan_to_body: float = 0.0
    body_to_scan: float = 0.0
    pose_prior: float = 1e-3
    hand_prior: float = 1e-3
    expression_prior: float = 1e-3
    jaw_prior: float = 1e-2
    shape_prior: float = 1e-2
    penetration: float = 0.0
    hand_surface: float = 0.0
    """Weight of the hand-region Chamfer term (cm²): within a box around each fitted hand
    (:attr:`Fitter.hand_margin`), every scan point to its nearest body vertex and every hand
    vertex to its nearest scan point, point to point, with no distance limit inside the box.
    The point-to-plane terms match only within ``max_match`` and with agreeing normals, so a
    finger fitted curled into the palm never sees the scan of the straight finger it should
    be; this term pulls it out."""
    face_surface: float = 0.0
    """Weight of the same Chamfer term over the face (:attr:`Fitter.face_vertices`, box
    margin :attr:`Fitter.face_margin`).  The point-to-plane terms leave the face free to
    slide along the scan, and an expression is mostly such sliding (lips, cheeks), so on
    bare skin the point-to-point pairs pin it."""
    clothing_sigma_cm: float | None = None
    """GMoF scale of the point-to-plane residuals on the clothing side, where the scan lies
    outside the body (None: ``sigma_cm`` both ways).  Small: clothing a few centimetres out
    stops pulling the body (and its shape) outwards, while body that sticks out of the scan
    is still pulled in at the full scale; a bare-skin scan has residuals near 0 either way."""
    hand_sigma_cm: float = 4.0
    """GMoF scale of the hand-region term."""
    optimizer: str = "lbfgs"
    """"lbfgs" (``iterations`` outer steps of up to 10 strong-Wolfe iterations; scan matches
    are refreshed once per outer step, so each step minimises a smooth energy) or "adam"."""
    sigma_cm: float | None = None
    """GMoF scale of this stage's distance terms (None: the fitter's); large early (≈ L2, so
    far landmarks still pull), small late (robust to wrong detections and clothing)."""
    temporal: float = 0.0
    """For a batch that is a sequence of frames: weight of the squared difference of order
    ``temporal_order`` over frames (cm² per frame^2k, mean over frames and landmarks) of the
    stage's landmarks, so that noise in the targets does not become frame-to-frame jitter."""
    temporal_order: int = 2
    """2: acceleration; 3: jerk (leaves constant accelerations alone, so the first and last
    frames of a curved path are pulled less)."""
    temporal_rotation: float = 0.0
    """The same on the free bones' rotations, as the change of their frame-to-frame rotation
    seen at each bone's far end (Δω · lever, cm, summed over bones): smooths what the
    landmarks do not see (twist about a straight limb)."""


def _expression_whitening(poser: Poser) -> tuple[Tensor, Tensor]:
    """(W, W⁻¹), both (n_expr, n_expr) symmetric: the fit moves z = e W⁻¹ instead of the
    expression e = z W, where W = G^-½ and G = B Bᵀ / M is the Gram matrix of the expression
    basis B (n_expr, 3V) in metres over the M vertices it moves.  A unit step of z in any
    direction moves them by a metre RMS, as a unit of u moves a bone's end.  Raw facial
    actions are badly conditioned for L-BFGS: a unit moves the face ~2 mm (hundreds of
    times less than a metre of u) and the 52 actions overlap (Anny's singular values span a
    factor of 120).  Measured (issue 13): a 0.4 smile was fitted 0.001; with a per-action
    scale alone it took 20 outer steps; whitened, 10."""
    basis = poser.expression_basis
    n = basis.shape[0]
    if n == 0:
        return torch.zeros(0, 0), torch.zeros(0, 0)
    # per vertex the expressions move (the face, not the whole body), so that a unit of z is
    # a metre RMS over the face, as a unit of u is a metre at a bone's end
    moved = int((basis.norm(dim=-1) > 1e-5).any(0).sum().clamp_min(1))
    flat = basis.reshape(n, -1).double()
    lam, q = torch.linalg.eigh(flat @ flat.T / moved)
    s = lam.clamp_min(float(lam.max()) * 1e-8).sqrt()
    whiten = (q / s) @ q.T
    colour = (q * s) @ q.T
    return whiten.float(), colour.float()


@dataclass
class FitState:
    """rotations (B, J, 3) absolute axis-angle; transl (B, 3); expression (B, n_expr);
    shape_offset (n_shape,) relative to the poser's build shape."""

    rotations: Tensor
    transl: Tensor
    expression: Tensor
    shape_offset: Tensor

    def detach(self) -> "FitState":
        values = (self.rotations, self.transl, self.expression, self.shape_offset)
        return FitState(*(t.detach().clone() for t in values))


@dataclass
class ScanTarget:
    """A scan (or any oriented point set) to fit to: points (N, 3), normals (N, 3) unit; and
    ``samples`` (M,) indices of the points used for the scan → body term."""

    points: np.ndarray
    normals: np.ndarray
    samples: np.ndarray
    tree: cKDTree = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.tree = cKDTree(self.points)

    @staticmethod
    def from_mesh(vertices: np.ndarray, faces: np.ndarray, samples: int = 6000,
                  seed: int = 0) -> "ScanTarget":  # fmt: skip
        import trimesh

        mesh = trimesh.Trimesh(vertices, faces, process=False)
        normals = np.asarray(mesh.vertex_normals, np.float64)
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(vertices), size=min(samples, len(vertices)), replace=False)
        return ScanTarget(np.asarray(vertices, np.float64), normals, np.sort(pick))


def _body_to_scan_pairs(
    vertices: np.ndarray, normals: np.ndarray, scan: "ScanTarget", max_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each body vertex (V, 3) with unit normal (V, 3) → its closest scan point within
    ``max_distance`` (m) whose normal agrees (cos > 0.5): (vertex indices (M,), scan point
    indices (M,))."""
    dist, q = scan.tree.query(vertices, distance_upper_bound=max_distance)
    ok = np.isfinite(dist)
    ok[ok] &= np.einsum("ij,ij->i", normals[ok], scan.normals[q[ok]]) > 0.5
    return np.flatnonzero(ok), q[ok]


def box_around(points: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners (3,) of the axis-aligned box of points (N, 3) grown by ``margin``."""
    return points.min(0) - margin, points.max(0) + margin


def in_box(points: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N,) bool: points (N, 3) inside the box (lo, hi)."""
    return ((points >= box[0]) & (points <= box[1])).all(1)


def gmof(squared: Tensor, sigma: float) -> Tensor:
    """Geman-McClure ρ of squared residuals: σ² r² / (σ² + r²) (≈ r² near 0, → σ² far)."""
    s2 = sigma * sigma
    return s2 * squared / (s2 + squared)


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """(B, V, 3) unit area-weighted vertex normals of (B, V, 3) vertices and (F, 3) faces."""
    tri = vertices[:, faces]  # (B, F, 3, 3)
    n = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    out = torch.zeros_like(vertices)
    for k in range(3):
        out.index_add_(1, faces[:, k], n)
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) minimising Σ‖R s_i + t − t_i‖² (no scale)."""
    a, b = source.mean(0), target.mean(0)
    h = (source - a).T @ (target - b)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, b - r @ a


class Fitter:
    """Fits a :class:`Poser` through a :class:`LandmarkRegressor` to per-frame targets.

    Args:
        body: the body model (topology, bone groups, part labels).
        poser: built at the shape to start from (``shape_step`` set if a stage frees shape).
        regressor: the landmark definitions.
        groups: landmark group → (K,) indices into the regressor's landmarks.
        sigma_cm: GMoF scale of all distance terms.
        max_match: scan/body pairs farther apart than this (m) are ignored.
        shape_bounds: allowed range of build shape + offset (Anny phenotype: [0, 1]).
        rotating: (J,) bool, the bones any stage may turn (default all); the others keep the
            rotation they start with (motion IK: bones with no target below them stay at rest).
    """

    def __init__(
        self,
        body: BodyModel,
        poser: Poser,
        regressor: LandmarkRegressor,
        groups: dict[str, np.ndarray],
        sigma_cm: float = 3.0,
        max_match: float = 0.05,
        shape_bounds: tuple[float, float] | None = None,
        rotating: Tensor | None = None,
    ) -> None:
        self.body, self.poser, self.regressor = body, poser, regressor
        self.groups = {k: torch.as_tensor(np.asarray(v), dtype=torch.long)
                       for k, v in groups.items()}  # fmt: skip
        self.sigma = sigma_cm
        self.max_match = max_match
        self.shape_bounds = shape_bounds
        fields = bone_fields(body)
        j = body.num_bones
        self.masks = {}
        keep = torch.ones(j, 1) if rotating is None else rotating.reshape(j, 1).float()
        for name, fld in _FIELD_OF.items():
            m = torch.zeros(j, 1)
            m[fields[fld]] = 1.0
            self.masks[name] = m * keep
        self.faces = body.faces
        self._segments = _bone_segments(body)
        # landmark-only stages pose just the vertices the regressor reads
        v = poser.num_vertices
        used = torch.unique(regressor.index[regressor.index < v])
        remap = torch.full((v + poser.rest_joints.shape[0],), -1, dtype=torch.long)
        remap[used] = torch.arange(len(used))
        remap[v:] = len(used) + torch.arange(poser.rest_joints.shape[0])
        self._lm_vertices = used
        self._lm_regressor = LandmarkRegressor(regressor.names, remap[regressor.index],
                                               regressor.weight, regressor.residual)  # fmt: skip
        self._matches: dict[int, tuple] = {}
        self._refresh = True
        self.lever = _lever_arms(body).unsqueeze(-1)  # (J, 1) metres
        self.prior_weight = secondary_bone_weights(body)  # (J,)
        self.expression_whiten, self.expression_colour = _expression_whitening(poser)
        # part of each vertex for the surface terms: 0 body, 1 face (+ eyes/mouth), 2/3 hands
        self.part_of = torch.where(body.part_labels == 4, 1, body.part_labels).long()
        #: (H,) vertex indices of each hand (the hand-region term, the finger search)
        self.hand_vertices = {side: (self.part_of == part).nonzero().flatten()
                              for side, part in (("left_hand", 2), ("right_hand", 3))}  # fmt: skip
        self.hand_margin = 0.05  # metres around a fitted hand's box (a straight finger's reach)
        #: (F,) the face's vertices (label FACE; not the eyes and mouth, which scans rarely see)
        self.face_vertices = (body.part_labels == PartLabel.FACE).nonzero().flatten()
        self.face_margin = 0.01
        #: (V,) cm: how far inside the scan each body vertex is fitted (tight clothing's
        #: thickness; NaN: unknown or loose, fitted one-sided) — see :func:`clothing_thickness`
        self.clothing_thickness: Tensor | None = None
        self._region_pairs: dict[tuple[int, str], list] = {}

    # ---- the pieces of the energy ---------------------------------------------------------
    def pose(self, state: FitState, vertices: Tensor | None = None) -> tuple[Tensor, Tensor]:
        offset = state.shape_offset if hasattr(self.poser, "shape_basis") else None
        return self.poser(state.rotations, state.transl, state.expression, offset, vertices)

    def landmark_energy(self, lm: Tensor, targets: Tensor, confidence: Tensor,
                        weights: dict[str, float], sigma: float) -> Tensor:  # fmt: skip
        d2 = ((lm - targets.nan_to_num()) * 100.0).square().sum(-1)  # (B, L) cm²
        total = lm.new_zeros(())
        for g, w in weights.items():
            if w == 0 or g not in self.groups:
                continue
            idx = self.groups[g]
            c = confidence[:, idx]
            total = total + w * (c * gmof(d2[:, idx], sigma)).sum() / c.sum().clamp_min(1.0)
        return total

    def surface_energy(
        self, vertices: Tensor, scans: list[ScanTarget], stage: Stage, sigma: float
    ) -> Tensor:
        total = vertices.new_zeros(())
        for b, scan in enumerate(scans):
            v = vertices[b]
            point_to_plane = stage.body_to_scan > 0 or stage.scan_to_body > 0
            if point_to_plane and (self._refresh or b not in self._matches):
                # the body's normals are fixed with the pairs, as the pairs are (they took a
                # sixth of a frame's fitting time when recomputed at every evaluation)
                n = vertex_normals(v.detach()[None], self.faces)[0]
                m2s, (s_idx, s_vi) = self._match(v.detach(), n, scan)
                self._matches[b] = (m2s, (s_idx, s_vi), n[s_vi])
            if point_to_plane:
                (m_idx, m_q), (s_idx, s_vi), s_normals = self._matches[b]
            else:
                (m_idx, m_q), (s_idx, s_vi) = _NO_PAIRS
            if stage.body_to_scan > 0 and len(m_idx):
                qp = torch.from_numpy(scan.points[m_q]).to(v)
                qn = torch.from_numpy(scan.normals[m_q]).to(v)
                r = ((v[m_idx] - qp) * qn).sum(-1) * 100.0  # > 0: body outside the scan
                rho = self._surface_rho(-r, m_idx, sigma, stage.clothing_sigma_cm)
                total = total + stage.body_to_scan * self._per_part(rho, m_idx)
            if stage.scan_to_body > 0 and len(s_idx):
                sp = torch.from_numpy(scan.points[scan.samples[s_idx]]).to(v)
                r = ((sp - v[s_vi]) * s_normals).sum(-1) * 100.0  # > 0: scan outside the body
                rho = self._surface_rho(r, s_vi, sigma, stage.clothing_sigma_cm)
                total = total + stage.scan_to_body * self._per_part(rho, s_vi)
            for weight, key in ((stage.hand_surface, "hands"), (stage.face_surface, "face")):
                if weight <= 0:
                    continue
                if self._refresh or (b, key) not in self._region_pairs:
                    self._region_pairs[b, key] = self._match_regions(v.detach(), scan, key)
                for s_pts, s_vi, r_vi, r_pts in self._region_pairs[b, key]:
                    sp = torch.from_numpy(s_pts).to(v)
                    rp = torch.from_numpy(r_pts).to(v)
                    d2 = ((sp - v[s_vi]) * 100.0).square().sum(-1)
                    e2 = ((v[r_vi] - rp) * 100.0).square().sum(-1)
                    total = total + weight * (
                        gmof(d2, stage.hand_sigma_cm).mean() + gmof(e2, stage.hand_sigma_cm).mean()
                    )
        return total / max(len(scans), 1)

    def _match_regions(self, v: Tensor, scan: ScanTarget, key: str) -> list:
        """Per region of ``key`` ("hands": each hand; "face"): (scan points in the region's
        box (N, 3), their nearest body vertex in the box (N,), the region's vertices (H,),
        their nearest scan points (H, 3)); regions without scan points in their box are
        skipped."""
        vd = v.numpy().astype(np.float64)
        if key == "hands":
            regions, margin = list(self.hand_vertices.values()), self.hand_margin
        else:
            regions, margin = [self.face_vertices], self.face_margin
        out = []
        for region in regions:
            if not len(region):
                continue
            box = box_around(vd[region.numpy()], margin)
            s_pts = scan.points[in_box(scan.points, box)]
            b_in = np.flatnonzero(in_box(vd, box))
            if len(s_pts) < 10 or not len(b_in):
                continue
            _, nearest_b = cKDTree(vd[b_in]).query(s_pts)
            _, nearest_s = cKDTree(s_pts).query(vd[region.numpy()])
            out.append((s_pts, torch.from_numpy(b_in[nearest_b]), region, s_pts[nearest_s]))
        return out

    def _surface_rho(self, outward: Tensor, vertex: Tensor, sigma: float,
                     clothing_sigma: float | None) -> Tensor:  # fmt: skip
        """ρ of point-to-plane residuals ``outward`` (cm, > 0 where the scan lies outside the
        body) at body vertices ``vertex``.

        Without :attr:`clothing_thickness`: GMoF with scale ``clothing_sigma`` on the clothing
        side (outward > 0) and ``sigma`` on the other.  With it, where a vertex's thickness
        t is known the body is fitted t inside the scan, both ways at ``sigma`` (the pull of
        the clothing all round a limb centres it in its sleeve); where it is not (loose
        clothing, no scan near) as without."""
        if clothing_sigma is None:
            one_sided = gmof(outward.square(), sigma)
        else:
            one_sided = torch.where(outward > 0, gmof(outward.square(), clothing_sigma),
                                    gmof(outward.square(), sigma))  # fmt: skip
        if self.clothing_thickness is None:
            return one_sided
        t = self.clothing_thickness.to(outward)[vertex]
        known = torch.isfinite(t)
        centred = gmof((outward - t.nan_to_num()).square(), sigma)
        return torch.where(known, centred, one_sided)

    def clothing_depth(
        self, vertices: Tensor, scan: ScanTarget, max_depth: float = 0.05
    ) -> np.ndarray:
        """(V,) how far (cm) the scan lies outside each posed body vertex (V, 3) along the
        scan's normal, NaN where no scan point with an agreeing normal is within
        ``max_depth`` (m) — the input of :func:`clothing_thickness`."""
        v = vertices.detach().reshape(-1, 3)
        vd = v.numpy().astype(np.float64)
        n = vertex_normals(v[None], self.faces)[0].numpy()
        idx, q = _body_to_scan_pairs(vd, n, scan, max_depth)
        depth = np.full(len(vd), np.nan)
        depth[idx] = np.einsum("ij,ij->i", scan.points[q] - vd[idx], scan.normals[q]) * 100
        return depth

    def _per_part(self, values: Tensor, vertex: Tensor) -> Tensor:
        """Mean of per-pair values within each body part (body, face, each hand), summed: a
        hand's few hundred pairs weigh as much as the body's thousands."""
        part = self.part_of[vertex]
        total = values.new_zeros(())
        for k in range(4):
            sel = part == k
            if sel.any():
                total = total + values[sel].mean()
        return total

    def _match(self, v: Tensor, n: Tensor, scan: ScanTarget):
        """Closest-point pairs with compatible normals, both ways: body vertex → scan point
        and scan sample → body vertex (index arrays)."""
        vd, nd = v.numpy().astype(np.float64), n.numpy()
        idx, q = _body_to_scan_pairs(vd, nd, scan, self.max_match)
        m2s = (torch.from_numpy(idx), q)
        s = scan.points[scan.samples]
        dist, vi = cKDTree(vd).query(s, distance_upper_bound=self.max_match)
        ok = np.isfinite(dist)
        ok[ok] &= np.einsum("ij,ij->i", nd[vi[ok]], scan.normals[scan.samples][ok]) > 0.5
        s2m = (np.flatnonzero(ok), torch.from_numpy(vi[ok]))
        return m2s, s2m

    def temporal_energy(self, lm: Tensor, state: FitState, stage: Stage) -> Tensor:
        """Differences of order k = ``stage.temporal_order`` over the batch (consecutive
        frames) of the stage's landmarks (B, L, 3) and of the free bones' rotations:
        λ_t mean ‖Δᵏx‖² + λ_tr Σ_bones mean ‖Δᵏ⁻¹ω · lever‖² (cm²), ω_t the rotation from
        frame t to t + 1 (the skew part of R_{t+1} R_tᵀ: sin θ · axis, free of axis-angle's
        wrap at π)."""
        k = stage.temporal_order
        e = lm.new_zeros(())
        if lm.shape[0] <= k:
            return e
        if stage.temporal > 0:
            used = [self.groups[g] for g, w in stage.landmarks.items() if w and g in self.groups]
            idx = torch.unique(torch.cat(used)) if used else torch.arange(lm.shape[1])
            d = torch.diff(lm[:, idx] * 100.0, n=k, dim=0)
            e = e + stage.temporal * d.square().sum(-1).mean()
        bones = self.stage_mask(stage)[:, 0].nonzero()[:, 0]
        if stage.temporal_rotation > 0 and len(bones):
            r = axis_angle_to_matrix(state.rotations[:, bones])  # (B, n, 3, 3)
            step = r[1:] @ r[:-1].transpose(-1, -2)
            skew = step - step.transpose(-1, -2)
            omega = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)
            d = torch.diff(omega, n=k - 1, dim=0) * self.lever[bones] * 100.0
            e = e + stage.temporal_rotation * d.square().sum((-1, -2)).mean()
        return e

    def stage_mask(self, stage: Stage) -> Tensor:
        """(J, 1) 1 for the bones ``stage`` may rotate."""
        return sum((self.masks[k] for k in stage.free if k in self.masks),
                   torch.zeros_like(self.masks["body"])).clamp(max=1.0)  # fmt: skip

    def prior_energy(self, state: FitState, stage: Stage) -> Tensor:
        rot = state.rotations
        sq = rot.square().sum(-1)  # (B, J)
        b = rot.shape[0]
        sq = sq * self.prior_weight
        e = stage.pose_prior * (sq * self.masks["body"][:, 0]).sum() / b
        hands = self.masks["left_hand"][:, 0] + self.masks["right_hand"][:, 0]
        e = e + stage.hand_prior * (sq * hands).sum() / b
        e = e + stage.jaw_prior * (sq * self.masks["jaw"][:, 0]).sum() / b
        e = e + stage.expression_prior * state.expression.square().sum() / b
        if "expression" in stage.free:  # a wall at the values a face takes (per unit²)
            low, high = self.body.expression_fit_range
            x = state.expression
            e = e + 10.0 * ((low - x).clamp_min(0).square() + (x - high).clamp_min(0).square()
                            ).sum() / b  # fmt: skip
        e = e + stage.shape_prior * state.shape_offset.square().sum()
        return e

    def penetration_energy(self, vertices: Tensor, joints: Tensor) -> Tensor:
        """Vertices (B, V, 3) inside the capsule of a bone (between posed joints (B, J, 3)) that
        they are not skinned to: Σ depth² per vertex (cm²), mean over the tested vertices."""
        seg = self._segments
        if seg is None:
            return vertices.new_zeros(())
        joints_a, joints_b, radius, allowed, idx = seg
        v = vertices[:, idx]  # (B, N, 3) candidate vertices (arms, hands, legs)
        a, bb = joints[:, joints_a], joints[:, joints_b]  # (B, S, 3)
        ab = bb - a
        t = ((v.unsqueeze(2) - a.unsqueeze(1)) * ab.unsqueeze(1)).sum(-1)
        t = (t / ab.square().sum(-1).unsqueeze(1).clamp_min(1e-8)).clamp(0, 1)
        closest = a.unsqueeze(1) + t.unsqueeze(-1) * ab.unsqueeze(1)
        depth = (radius - (v.unsqueeze(2) - closest).norm(dim=-1)).clamp_min(0) * 100.0
        depth = depth * (~allowed).float()  # (N, S): a vertex may sit in its own bones' capsules
        return depth.square().sum(-1).mean()

    # ---- the stages ----------------------------------------------------------------------------
    def run(
        self,
        state: FitState,
        stages: list[Stage],
        targets: Tensor,
        confidence: Tensor,
        scans: list[ScanTarget] | None = None,
    ) -> tuple[FitState, list[dict]]:
        """Run ``stages`` from ``state`` on targets (B, L, 3) with confidence (B, L) (0 =
        missing) and optional per-frame scans → the fitted state and a log per stage (energy
        at start and end, seconds)."""
        state = state.detach()
        confidence = torch.where(torch.isfinite(targets).all(-1), confidence, 0.0)
        log = []
        for stage in stages:
            state, entry = self._run_stage(state, stage, targets, confidence, scans)
            log.append(entry)
        return state, log

    def evaluate(
        self,
        state: FitState,
        stage: Stage,
        targets: Tensor,
        confidence: Tensor,
        scans: list[ScanTarget] | None = None,
    ) -> float:
        """``stage``'s energy at ``state`` (fresh correspondences; inputs as :meth:`run`):
        what two fits of the same frame are compared by."""
        confidence = torch.where(torch.isfinite(targets).all(-1), confidence, 0.0)
        return self._fresh_energy(state.detach(), stage, targets, confidence, scans)

    def _fresh_energy(self, state, stage, targets, confidence, scans) -> float:
        """``stage``'s energy at ``state`` with the scan correspondences matched anew."""
        self._refresh = True
        with torch.no_grad():
            return float(self.energy(state, stage, targets, confidence, scans))

    def _run_stage(self, state, stage, targets, confidence, scans) -> tuple[FitState, dict]:
        unknown = set(stage.free) - set(FREE)
        if unknown:
            raise ValueError(f"stage {stage.name}: unknown free parameters {sorted(unknown)}")
        mask = self.stage_mask(stage)
        # rotations are optimised as u = θ · lever (metres of motion at the bone's far end),
        # so a finger and the spine get gradients of the same scale (a diagonal
        # preconditioner; without it L-BFGS crawls on the hands)
        u = (state.rotations * self.lever).detach()
        # and a free expression as whitened face motion z (e = z W, see _expression_whitening)
        fit_expression = "expression" in stage.free
        whiten = self.expression_whiten.to(u)
        ex = (state.expression @ self.expression_colour.to(u)).detach() if fit_expression else None
        tensors = {"rot": u, "transl": state.transl,
                   "expr": ex, "shape": state.shape_offset}  # fmt: skip
        train = [tensors["rot"]] if mask.any() else []
        if "transl" in stage.free:
            train.append(tensors["transl"])
        if fit_expression:
            train.append(tensors["expr"])
        if "shape" in stage.free:
            train.append(tensors["shape"])
        for t in train:
            t.requires_grad_(True)
        start, first = time.perf_counter(), None
        self._refresh = True

        def closure():
            nonlocal first
            opt.zero_grad()
            state.rotations = u / self.lever
            if fit_expression:
                state.expression = ex @ whiten
            energy = self.energy(state, stage, targets, confidence, scans)
            self._refresh = False
            first = float(energy.detach()) if first is None else first
            energy.backward()
            if tensors["rot"].grad is not None:
                tensors["rot"].grad *= mask
            return energy

        if stage.optimizer == "lbfgs":
            opt = torch.optim.LBFGS(train, lr=1.0, max_iter=10, history_size=20,
                                    line_search_fn="strong_wolfe")  # fmt: skip
        elif stage.optimizer == "adam":
            opt = torch.optim.Adam(train, lr=stage.lr)
        else:
            raise ValueError(f"stage {stage.name}: unknown optimizer {stage.optimizer!r}")
        for _ in range(stage.iterations):
            self._refresh = True
            opt.step(closure)
            self._clamp_shape(state, stage)
        state.rotations = (u / self.lever).detach()
        if fit_expression:  # the wall (prior_energy) keeps it near; a step clamp would break
            # L-BFGS's history
            state.expression = (ex @ whiten).detach().clamp(*self.body.expression_fit_range)
        last = self._fresh_energy(state, stage, targets, confidence, scans)
        entry = {"stage": stage.name, "energy_start": first, "energy_end": last,
                 "iterations": stage.iterations,
                 "seconds": round(time.perf_counter() - start, 3)}  # fmt: skip
        return state.detach(), entry

    def _clamp_shape(self, state: FitState, stage: Stage) -> None:
        if self.shape_bounds is None or "shape" not in stage.free:
            return
        with torch.no_grad():
            center = self.poser.shape_center
            low, high = self.shape_bounds
            state.shape_offset.copy_((center + state.shape_offset).clamp(low, high) - center)

    def energy(self, state, stage, targets, confidence, scans) -> Tensor:
        surface = bool(scans) and (stage.scan_to_body > 0 or stage.body_to_scan > 0
                                   or stage.hand_surface > 0 or stage.face_surface > 0)
        if not surface and stage.penetration == 0:  # landmarks only: pose the few vertices used
            vertices, joints = self.pose(state, self._lm_vertices)
            lm = self._lm_regressor(vertices, joints)
        else:
            vertices, joints = self.pose(state)
            lm = self.regressor(vertices, joints)
        sigma = self.sigma if stage.sigma_cm is None else stage.sigma_cm
        e = self.landmark_energy(lm, targets, confidence, stage.landmarks, sigma)
        if stage.temporal > 0 or stage.temporal_rotation > 0:
            e = e + self.temporal_energy(lm, state, stage)
        if surface:
            e = e + self.surface_energy(vertices, scans, stage, sigma)
        if stage.penetration > 0:
            e = e + stage.penetration * self.penetration_energy(vertices, joints)
        return e + self.prior_energy(state, stage)

    # ---- initialisation ----------------------------------------------------------------------
    def initial_state(self, batch: int) -> FitState:
        p = self.poser
        j = p.rest_joints.shape[0]
        n_shape = p.shape_basis.shape[0] if hasattr(p, "shape_basis") else 0
        return FitState(torch.zeros(batch, j, 3), torch.zeros(batch, 3),
                        torch.zeros(batch, p.expression_basis.shape[0]),
                        torch.zeros(n_shape))  # fmt: skip

    def align(self, state: FitState, targets: Tensor, confidence: Tensor,
              torso: np.ndarray) -> FitState:  # fmt: skip
        """Set each frame's global rotation and translation by Kabsch on the ``torso``
        landmarks (shoulders, hips) of the current pose; frames with < 3 of them are kept."""
        state = state.detach()
        with torch.no_grad():
            zero = state.detach()
            zero.rotations[:, 0] = 0
            zero.transl[:] = 0
            vertices, joints = self.pose(zero)
            lm = self.regressor(vertices, joints).numpy()
        root = self.poser.rest_joints[0].numpy()
        for b in range(targets.shape[0]):
            ok = torso[
                (confidence[b, torso] > 0).numpy()
                & torch.isfinite(targets[b, torso]).all(-1).numpy()
            ]
            if len(ok) < 3:
                continue
            r, t = kabsch(lm[b, ok].astype(np.float64), targets[b, ok].numpy().astype(np.float64))
            # x = R (a − r0) + r0 + transl  ⇒  transl = t + R r0 − r0
            state.rotations[b, 0] = matrix_to_axis_angle(torch.from_numpy(r).float())
            state.transl[b] = torch.from_numpy(t + r @ root - root).float()
        return state


#: Prior weight of a body model's secondary bones relative to the main joints: Anny's twist
#: halves of the limbs (upperarm02, …) and its metacarpals and toes only refine the skinning;
#: a pose needs the main joint of each segment, so the fit should not split rotations
#: between the two (which leaves landmarks unchanged but moves the skin).
SECONDARY_WEIGHT = 200.0
_ANNY_SECONDARY = ("upperarm02", "lowerarm02", "upperleg02", "lowerleg02", "metacarpal", "toe")


def secondary_bone_weights(body: BodyModel) -> Tensor:
    """(J,) per-bone weights of the pose prior: 1, or :data:`SECONDARY_WEIGHT` for Anny's
    secondary bones (SMPL-X has none)."""
    w = torch.ones(body.num_bones)
    if body.name == "anny":
        for j, name in enumerate(body.bone_names):
            if name.startswith(_ANNY_SECONDARY):
                w[j] = SECONDARY_WEIGHT
    return w


def _lever_arms(body: BodyModel, minimum: float = 0.02) -> Tensor:
    """(J,) distance from each bone's head to the farthest canonical vertex it moves (the
    vertices skinned to it or to a descendant), at least ``minimum`` metres."""
    j = body.num_bones
    owner = body.skinning_weights.argmax(1)
    ancestors = torch.zeros(j, j, dtype=torch.bool)  # ancestors[a, d]: a is d or above it
    for d in range(j):
        a = d
        while a >= 0:
            ancestors[a, d] = True
            a = body.parents[a]
    cano_v, cano_j = body.canonical_vertices, body.canonical_joints
    out = torch.full((j,), minimum)
    for a in range(j):
        moved = ancestors[a][owner]
        if moved.any():
            out[a] = max(minimum, float((cano_v[moved] - cano_j[a]).norm(dim=-1).max()))
    return out


def _bone_segments(body: BodyModel):
    """Capsules along the arm and leg bones for the penetration term, or None.

    Each capsule joins a bone head to its child's head; its radius is the median distance of
    the canonical vertices mostly skinned to it.  A vertex is tested against every capsule
    except those of bones it carries weight on (and their neighbours)."""
    j_names = body.bone_names
    weights = body.skinning_weights
    dominant = weights.argmax(1)
    cano_j = body.canonical_joints
    kids: dict[int, list[int]] = {}
    for j, p in enumerate(body.parents):
        if p >= 0:
            kids.setdefault(p, []).append(j)
    children = {}
    for j, ks in kids.items():  # the child that continues the bone's direction (spine → neck)
        p = body.parents[j]
        axis = cano_j[j] - cano_j[p] if p >= 0 else torch.tensor([0.0, 1.0, 0.0])
        children[j] = max(ks, key=lambda k: float(torch.nn.functional.cosine_similarity(
            cano_j[k] - cano_j[j], axis, dim=0)))  # fmt: skip
    cano_v = body.canonical_vertices
    segments = []
    keys = ("upperarm", "lowerarm", "upperleg", "lowerleg", "elbow", "knee", "_shoulder",
            "_hip", "forearm", "spine")  # fmt: skip
    for j, name in enumerate(j_names):
        low = name.lower()
        if not any(k in low for k in keys) or j not in children:
            continue
        mine = (dominant == j).nonzero().flatten()
        if len(mine) < 20:
            continue
        a, b = cano_j[j], cano_j[children[j]]
        ab = b - a
        t = (((cano_v[mine] - a) @ ab) / ab.square().sum().clamp_min(1e-8)).clamp(0, 1)
        dist = (cano_v[mine] - (a + t[:, None] * ab)).norm(dim=-1)
        segments.append((j, children[j], float(dist.median()) * 0.8))
    if not segments:
        return None
    ja = torch.tensor([s[0] for s in segments])
    jb = torch.tensor([s[1] for s in segments])
    radius = torch.tensor([s[2] for s in segments])
    # candidate vertices: those of limbs and hands (where self-penetration happens in fits)
    limb_bones = set(ja.tolist()) | {j for j, n in enumerate(j_names)
                                     if "hand" in n.lower() or "wrist" in n.lower()
                                     or "finger" in n.lower()}  # fmt: skip
    idx = torch.tensor([i for i, d in enumerate(dominant.tolist()) if d in limb_bones])
    if len(idx) > 3000:
        idx = idx[torch.linspace(0, len(idx) - 1, 3000).long()]
    neighbours = torch.zeros(body.num_bones, len(segments), dtype=torch.bool)
    for s, (a, b, _) in enumerate(segments):
        for bone in (a, b, body.parents[a]):
            if bone >= 0:
                neighbours[bone, s] = True
        for c, p in enumerate(body.parents):
            if p in (a, b):
                neighbours[c, s] = True
    carried = weights[idx] > 0.05  # (N, J)
    allowed = (carried.float() @ neighbours.float()) > 0  # (N, S)
    return ja, jb, radius, allowed, idx


def thickness_bins(body: BodyModel, width: float = 0.03, min_length: float = 0.04) -> np.ndarray:
    """(V,) ring of each body-part vertex for :func:`clothing_thickness`: the canonical
    skeleton segment (parent joint → joint, at least ``min_length`` m) nearest to it and its
    ``width`` (m) slice along that segment; −1 for face and hand vertices.  A garment's
    thickness changes along a limb (a sleeve ends at the forearm) far more than around it,
    and a ring by nearest segment goes all round (by dominant bone it would not: the front of
    the chest is skinned to other bones than the back)."""
    v = body.canonical_vertices.detach().cpu().numpy().astype(np.float64)
    joints = body.canonical_joints.detach().cpu().numpy().astype(np.float64)
    on_body = np.flatnonzero(body.part_labels.detach().cpu().numpy() == 0)
    parents = np.asarray(body.parents)
    child = np.flatnonzero(parents >= 0)
    a, b = joints[parents[child]], joints[child]
    keep = np.linalg.norm(b - a, axis=1) >= min_length
    a, b = a[keep], b[keep]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    p = v[on_body]
    s = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / length**2, 0.0, 1.0)  # (N, S)
    dist = np.linalg.norm(p[:, None] - (a[None] + s[..., None] * ab[None]), axis=-1)
    seg = dist.argmin(1)
    slices = np.ceil(length / width).astype(np.int64) + 1
    offset = np.concatenate([[0], np.cumsum(slices)[:-1]])
    along = np.floor(s[np.arange(len(p)), seg] * length[seg] / width).astype(np.int64)
    bins = np.full(len(v), -1, np.int64)
    bins[on_body] = offset[seg] + along
    return bins


def clothing_thickness(
    depths: np.ndarray, bins: np.ndarray, loose_cm: float = 4.0, skin_cm: float = 1.0,
    min_count: int = 8,
) -> np.ndarray:  # fmt: skip
    """Tight clothing's thickness (V,) cm from per-frame :meth:`Fitter.clothing_depth` (F, V).

    Per vertex the median depth over the frames; a vertex deeper than ``loose_cm`` (a skirt
    away from the legs) or never matched is NaN (fitted one-sided).  The others take the
    median of their ring (:func:`thickness_bins`, at least ``min_count`` tight vertices):
    a body fitted off-centre in a sleeve reads thin on one side and thick on the other, and
    the ring's median is the sleeve's thickness on both, so the next fit is pulled back to the
    centre.  Face and hand vertices (bin −1) are 0 where their own depth is within
    ``skin_cm``, else NaN.  Never negative: the body is never fitted outside the scan."""
    import warnings

    with warnings.catch_warnings():  # all-NaN columns: never matched
        warnings.simplefilter("ignore", RuntimeWarning)
        d = np.nanmedian(np.atleast_2d(depths), axis=0)
    t = np.full(d.shape, np.nan)
    tight = np.isfinite(d) & (d < loose_cm)
    bare = (bins < 0) & tight & (np.abs(d) < skin_cm)
    t[bare] = 0.0
    ring = tight & (bins >= 0)
    ids, inverse = np.unique(bins[ring], return_inverse=True)
    members = np.flatnonzero(ring)
    for k in range(len(ids)):
        sel = members[inverse == k]
        if len(sel) >= min_count:
            t[sel] = np.median(d[sel])
    return np.clip(t, 0.0, None)
