"""ARKit facial actions → SMPL-X expression, jaw and eye poses, by a least-squares fit.

SMPL-X has no ARKit blend shapes: its face is 10 expression coefficients ψ (a linear basis)
plus jaw and eye rotations.  The map from the 52 ARKit curves c to SMPL-X is built once per
SMPL-X model file, through Anny, whose 52 facial actions *are* the ARKit set:

1. **Anny's actions.**  Anny in its rest pose, one action at a time at weight 1: the displacement
   of its face skin (part label face: no eyeballs, mouth cavity or tongue, which SMPL-X lacks),
   and the rotation of each eyeball (Kabsch on the vertices skinned to ``eye.L`` / ``eye.R``).
2. **Heads aligned.**  Both rest heads are in the xavatar frame (Y up, facing +Z), so a scale
   and a translation suffice: they take Anny's eye centres onto SMPL-X's eye joints (the
   landmark both models place alike; Anny's jaw bone starts above its head bone, SMPL-X's
   below, so head and jaw joints would pull the fit apart).
3. **Transfer.**  Every SMPL-X face vertex (labels face and eyes/mouth, none skinned to an eye)
   takes the displacement of its nearest point on Anny's aligned face surface (barycentric,
   scaled by the alignment scale), faded to 0 between 1 and 3 cm from that surface.
4. **Fit.**  ψ_k = the ridge least-squares solution of B ψ ≈ D_k, where B is SMPL-X's expression
   basis on those vertices (the body evaluated at unit expressions: exact, SMPL-X is linear in
   ψ).  The jaw actions (jawOpen, jawLeft, jawRight, jawForward) are also fitted as a jaw
   rotation plus ψ (Levenberg–Marquardt through the real model, ψ in closed form); the
   rotation is kept where it reproduces the displacement better.  Actions that rotate Anny's
   eyeballs (eyeLook*) give that rotation to SMPL-X's eye_pose as it is (same frame), their
   eyelid motion to ψ.

The result is linear in c: ψ = M c (M: n_expr × 52), jaw = J c, eyes = E c (axis-angle sums,
a small-angle approximation when several act at once).  Per action the report gives where it
went, its relative residual ‖fit − D‖ / ‖D‖ on the SMPL-X face, and the RMS displacement.

M is cached in the xavatar cache folder as ``.npz`` (no pickles), keyed by the SHA-256 of the
SMPL-X model file, the fit version and Anny's version; written atomically.
"""

import hashlib
import logging
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh

from xavatar.body.base import BodyModel, BodyParams
from xavatar.body.parts import PartLabel
from xavatar.errors import BodyModelError
from xavatar.io import cache_dir

log = logging.getLogger(__name__)

#: Bump when the fit changes: cached maps of another version are not reused.
FIT_VERSION = 1
#: Transferred displacements fade from full to 0 between these distances (m, SMPL-X units) of
#: a SMPL-X face vertex to Anny's aligned face surface.
NEAR, FAR = 0.01, 0.03
#: Ridge weight, relative to the mean squared norm of SMPL-X's expression directions.
RIDGE = 1e-4
#: Actions whose transferred displacement has a smaller RMS (m) are left at rest.
MIN_DISPLACEMENT = 5e-5
#: Eyeball rotations below this (rad) are treated as no eye motion.
MIN_EYE_ANGLE = np.radians(0.5)
JAW_ACTIONS = ("jawOpen", "jawLeft", "jawRight", "jawForward")
FACE_LABELS = (int(PartLabel.FACE), int(PartLabel.EYES_MOUTH))
SMPLX_EYES = ("left_eye_smplhf", "right_eye_smplhf")
ANNY_EYES = ("eye.L", "eye.R")


@dataclass
class SMPLXFaceMap:
    """The linear map from ARKit curves to SMPL-X; arrays per action k (A = 52 actions).

    expression (n_expr, A), jaw (3, A), eyes (6, A: left then right eye axis-angle);
    residual (A,) relative residual of the kept fit, expression_residual (A,) that of ψ alone;
    displacement_mm (A,) RMS transferred displacement; eye_degrees (A, 2) eyeball rotation and
    eye_fit_mm (A, 2) how far Anny's eyeball vertices are from that rigid rotation (max);
    targets (A,) where each action went: "expression", "jaw+expression", "eyes+expression",
    "eyes" (eyeballs only, no face motion transferred) or "rest"."""

    labels: list[str]
    expression: np.ndarray
    jaw: np.ndarray
    eyes: np.ndarray
    residual: np.ndarray
    expression_residual: np.ndarray
    displacement_mm: np.ndarray
    eye_degrees: np.ndarray
    eye_fit_mm: np.ndarray
    targets: list[str]
    scale: float
    offset: np.ndarray
    transfer_mm: np.ndarray  # (3,) mean, 95th percentile and max distance to Anny's face
    key: str = ""
    cache_file: str = ""
    from_cache: bool = field(default=False, compare=False)

    def apply(self, curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ARKit curves (T, A) → expression (T, n_expr), jaw_pose (T, 3), eye_pose (T, 6)."""
        c = np.asarray(curves, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != len(self.labels):
            raise BodyModelError(f"ARKit curves must be (T, {len(self.labels)}), got {c.shape}")
        return c @ self.expression.T, c @ self.jaw.T, c @ self.eyes.T

    def report(self) -> dict:
        """What was mapped where (and what was left at rest), with the residuals."""
        actions = {}
        for k, name in enumerate(self.labels):
            to = self.targets[k]
            entry = {"to": to, "displacement_mm": round(float(self.displacement_mm[k]), 3)}
            if "expression" in to:
                entry["residual"] = round(float(self.residual[k]), 4)
            if to == "jaw+expression":
                entry["expression_only_residual"] = round(float(self.expression_residual[k]), 4)
                entry["jaw_degrees"] = round(float(np.degrees(np.linalg.norm(self.jaw[:, k]))), 2)
            if to.startswith("eyes"):
                entry["eye_degrees"] = [round(float(d), 2) for d in self.eye_degrees[k]]
                entry["eyeball_rigid_fit_mm"] = [round(float(d), 2) for d in self.eye_fit_mm[k]]
            actions[name] = entry
        fitted = [k for k, t in enumerate(self.targets) if "expression" in t]
        distance = dict(zip(("mean", "p95", "max"), self.transfer_mm.round(2).tolist(),
                            strict=True))  # fmt: skip
        return {
            "method": "least-squares fit through Anny's facial actions (docs/motion.md)",
            "cache": self.cache_file, "from_cache": self.from_cache,
            "alignment": {"scale": round(self.scale, 5), "offset_m": self.offset.round(5).tolist(),
                          "distance_to_anny_face_mm": distance},
            "mean_residual": round(float(self.residual[fitted].mean()), 4) if fitted else None,
            "left_at_rest": [self.labels[k] for k, t in enumerate(self.targets) if t == "rest"],
            "actions": actions,
        }  # fmt: skip


# ---- cache -----------------------------------------------------------------------------------
def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def face_map_key(model_file: str | Path) -> str:
    """Cache key of the map for an SMPL-X model file: its content hash, the fit and Anny's
    version (read from the package metadata: importing anny takes seconds)."""
    from importlib.metadata import version

    return f"arkit-smplx-v{FIT_VERSION}-anny{version('anny')}-{file_sha256(model_file)[:32]}"


_ARRAYS = ("expression", "jaw", "eyes", "residual", "expression_residual", "displacement_mm",
           "eye_degrees", "eye_fit_mm", "offset", "transfer_mm")  # fmt: skip


def save_face_map(face_map: SMPLXFaceMap, path: Path) -> None:
    """Write atomically (a temporary file in the same folder, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, labels=np.array(face_map.labels), targets=np.array(face_map.targets),
                     scale=np.float64(face_map.scale), key=np.array(face_map.key),
                     **{k: getattr(face_map, k) for k in _ARRAYS})  # fmt: skip
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_face_map(path: Path, n_expression: int) -> SMPLXFaceMap | None:
    """A cached map, or None when the file is missing, unreadable or of other sizes."""
    try:
        with np.load(path, allow_pickle=False) as f:
            m = SMPLXFaceMap(labels=[str(x) for x in f["labels"]],
                             targets=[str(x) for x in f["targets"]], scale=float(f["scale"]),
                             key=str(f["key"]), **{k: f[k] for k in _ARRAYS})  # fmt: skip
    except FileNotFoundError:
        return None
    except Exception as exc:  # a corrupt cache file is rebuilt, never trusted
        log.warning("ignoring the unreadable cached face map %s (%s)", path, exc)
        return None
    a = len(m.labels)
    if m.expression.shape != (n_expression, a) or m.jaw.shape != (3, a) or m.eyes.shape != (6, a):
        return None
    if not all(np.isfinite(getattr(m, k)).all() for k in _ARRAYS):
        return None
    m.cache_file, m.from_cache = str(path), True
    return m


def smplx_face_map(
    body: BodyModel, anny: BodyModel | None = None, anny_face: "AnnyFace | None" = None
) -> SMPLXFaceMap:
    """The ARKit → SMPL-X map of ``body``'s model file: from the cache, else fitted (a few
    seconds, plus building Anny when neither ``anny`` nor its ``anny_face`` actions are given)
    and cached."""
    model_file = getattr(body, "model_file", None)
    if body.name != "smplx" or model_file is None:
        raise BodyModelError("the ARKit → SMPL-X face map needs an SMPL-X body model")
    key = face_map_key(model_file)
    path = cache_dir() / f"{key}.npz"
    cached = load_face_map(path, body.n_expression)
    if cached is not None and cached.key == key:
        return cached
    log.info("fitting the ARKit → SMPL-X face map once (cached in %s)", path.parent)
    if anny is None and anny_face is None:
        from xavatar.body import create_body_model

        anny = create_body_model("anny")
    face_map = fit_face_map(body, anny, anny_face)
    face_map.key, face_map.cache_file = key, str(path)
    save_face_map(face_map, path)
    return face_map


# ---- geometry --------------------------------------------------------------------------------
@dataclass
class AnnyFace:
    """Anny's rest face (xavatar frame) and its 52 actions, for the transfer."""

    labels: list[str]
    vertices: np.ndarray  # (V, 3) rest vertices (all of Anny)
    faces: np.ndarray  # (F, 3) the face skin: triangles of face-labelled vertices
    displacement: np.ndarray  # (A, V, 3) per action at weight 1
    eye_centres: np.ndarray  # (2, 3) left, right eyeball centroid
    eye_rotations: np.ndarray  # (A, 2, 3) axis-angle of each eyeball per action
    eye_fit_mm: np.ndarray  # (A, 2) max Kabsch residual of the eyeball vertices


def kabsch(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation R (3, 3) that best takes the points x onto y (both (N, 3), each about its own
    centroid) and the largest residual."""
    xc, yc = x - x.mean(0), y - y.mean(0)
    u, _, vt = np.linalg.svd(xc.T @ yc)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, float(np.linalg.norm(xc @ r.T - yc, axis=1).max())


def rotation_vector(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def anny_face_actions(anny: BodyModel) -> AnnyFace:
    """Pose Anny (rest pose, default shape) with each facial action alone at weight 1."""
    labels = list(anny.expression_labels)
    n = len(labels)
    p = anny.zero_params(n + 1)
    p.expression[1:] = torch.eye(n, dtype=p.expression.dtype, device=p.expression.device)
    with torch.no_grad():
        v = anny(p, validate=False).vertices.double().cpu().numpy()
    top = anny.skinning_weights.argmax(-1).cpu().numpy()
    eye_bones = [anny.bone_names.index(b) for b in ANNY_EYES]
    region = anny.part_labels.cpu().numpy() == int(PartLabel.FACE)
    faces = anny.faces.cpu().numpy()
    faces = faces[region[faces].all(1)]
    rest, disp = v[0], v[1:] - v[:1]
    rotations, fit_mm = np.zeros((n, 2, 3)), np.zeros((n, 2))
    centres = np.zeros((2, 3))
    for side, bone in enumerate(eye_bones):
        idx = np.nonzero(top == bone)[0]
        centres[side] = rest[idx].mean(0)
        for k in range(n):
            if np.abs(disp[k, idx]).max() < 1e-7:
                continue
            r, res = kabsch(rest[idx], rest[idx] + disp[k, idx])
            rotations[k, side], fit_mm[k, side] = rotation_vector(r), res * 1000
    return AnnyFace(labels, rest, faces, disp, centres, rotations, fit_mm)


def closest_surface_points(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point on the triangle mesh (vertices, faces) of each of points (N, 3):
    → triangle index (N,), barycentric weights (N, 3), distance (N,)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    closest, distance, tri = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    return tri, bary, distance


def _rest(body: BodyModel, batch: int) -> BodyParams:
    """Rest pose, zero expression and the model's mean shape (the map belongs to the file)."""
    p = body.zero_params(batch)
    if bool(body.subject_shape.abs().max() > 0):  # else the body's own shape is the mean
        p.shape = p.expression.new_zeros(batch, body.n_shape)
    return p


@dataclass
class SMPLXFace:
    """The SMPL-X side: face vertices (indices), rest positions, expression basis."""

    index: np.ndarray  # (S,) SMPL-X face vertices (none skinned to an eye)
    rest: np.ndarray  # (S, 3)
    basis: np.ndarray  # (S·3, n_expr) displacement of each unit expression
    eye_joints: np.ndarray  # (2, 3)


def smplx_face(body: BodyModel) -> SMPLXFace:
    """SMPL-X's face vertices in the rest pose (mean shape) and its expression basis there."""
    eyes = [body.bone_names.index(b) for b in SMPLX_EYES]
    eye_weight = body.skinning_weights[:, eyes].sum(-1).cpu().numpy()
    keep = np.isin(body.part_labels.cpu().numpy(), FACE_LABELS) & (eye_weight < 0.01)
    index = np.nonzero(keep)[0]
    if len(index) < 10:
        raise BodyModelError(f"{body.model_file}: the SMPL-X face has only {len(index)} labelled "
                             "vertices; the part labels do not mark a face")  # fmt: skip
    n = body.n_expression
    p = _rest(body, n + 1)
    p.expression[1:] = torch.eye(n, dtype=p.expression.dtype, device=p.expression.device)
    with torch.no_grad():
        out = body(p, validate=False)
    v = out.vertices.double().cpu().numpy()[:, index]
    basis = (v[1:] - v[:1]).reshape(n, -1).T
    joints = out.joints[0, eyes].double().cpu().numpy()
    return SMPLXFace(index, v[0], basis, joints)


def align_heads(anny_eyes: np.ndarray, smplx_eyes: np.ndarray) -> tuple[float, np.ndarray]:
    """Scale s and offset t with s·anny + t = smplx for the eye centres (2, 3): the
    least-squares similarity without rotation (both heads face +Z, Y up)."""
    a_mid, s_mid = anny_eyes.mean(0), smplx_eyes.mean(0)
    a, s = anny_eyes - a_mid, smplx_eyes - s_mid
    scale = float((a * s).sum() / (a * a).sum())
    if not np.isfinite(scale) or scale <= 0:
        raise BodyModelError("cannot align the heads: the SMPL-X eye joints are not left/right")
    return scale, s_mid - scale * a_mid


def transfer_displacements(
    anny_face: AnnyFace, target: np.ndarray, scale: float, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Anny's action displacements at the SMPL-X face vertices ``target`` (S, 3):
    → (A, S, 3) displacements (SMPL-X units) and the distances (S,) to Anny's face surface."""
    aligned = scale * anny_face.vertices + offset
    tri, bary, distance = closest_surface_points(target, aligned, anny_face.faces)
    corners = anny_face.faces[tri]  # (S, 3)
    d = np.einsum("sc,ascx->asx", bary, anny_face.displacement[:, corners])
    fade = np.clip((FAR - distance) / (FAR - NEAR), 0.0, 1.0)
    return scale * d * fade[None, :, None], distance


def _ridge_solver(basis: np.ndarray) -> np.ndarray:
    """(n_expr, S·3): ψ = P d, the ridge least-squares solution of basis ψ ≈ d."""
    gram = basis.T @ basis
    lam = RIDGE * np.trace(gram) / max(len(gram), 1)
    return np.linalg.solve(gram + lam * np.eye(len(gram)), basis.T)


def _fit_jaw(body: BodyModel, face: SMPLXFace, solver: np.ndarray, target: np.ndarray):
    """Jaw rotation (3,) and ψ minimising ‖J(jaw) + B ψ − D‖, ψ in closed form for each jaw
    (variable projection); Levenberg–Marquardt on the jaw, with forward differences through
    the real model."""
    d = target.reshape(-1)
    basis = face.basis

    def project(r: np.ndarray) -> np.ndarray:  # the part of r that no ψ explains
        return r - basis @ (solver @ r)

    def faces_at(jaws: np.ndarray) -> np.ndarray:  # (K, 3) jaw poses → (K, S·3)
        p = _rest(body, len(jaws))
        p.jaw_pose = torch.as_tensor(jaws, dtype=p.jaw_pose.dtype, device=p.jaw_pose.device)
        with torch.no_grad():
            v = body(p, validate=False).vertices[:, face.index].double()
        return (v.cpu().numpy() - face.rest).reshape(len(jaws), -1)

    # each batch: a trial jaw and its three forward differences, so an accepted trial
    # already carries the Jacobian of the next step
    jaw, mu, h = np.zeros(3), 1e-3, 1e-3
    steps = np.concatenate([np.zeros((1, 3)), h * np.eye(3)])

    def linearise(at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return project(d - at[0]), -project(((at[1:] - at[0]) / h).T)  # r, ∂r/∂jaw (S·3, 3)

    r, jac = linearise(faces_at(jaw + steps))
    for _ in range(20):
        loss = r @ r
        gram, grad = jac.T @ jac, jac.T @ r
        step = -np.linalg.solve(gram + mu * np.trace(gram) / 3 * np.eye(3), grad)
        r_new, jac_new = linearise(faces_at(jaw + step + steps))
        if r_new @ r_new >= loss:  # rejected: damp more, or stop
            mu *= 8
            if mu > 1e3:
                break
            continue
        jaw, r, jac, mu = jaw + step, r_new, jac_new, max(mu / 8, 1e-6)
        if np.linalg.norm(step) < 1e-4 or loss - r @ r < 1e-4 * loss:
            break
    psi = solver @ (d - faces_at(jaw[None])[0])
    return jaw, psi


def _residuals(body: BodyModel, face: SMPLXFace, target: np.ndarray, psi, jaw, eyes) -> np.ndarray:
    """‖posed face − rest face − D_k‖ / ‖D_k‖ through the real model, for K fits at once:
    target (K, S, 3), psi (K, n_expr), jaw (K, 3), eyes (K, 6) → (K,)."""
    p = _rest(body, len(target))
    like = {"dtype": p.expression.dtype, "device": p.expression.device}
    p.expression = torch.as_tensor(psi, **like)
    p.jaw_pose = torch.as_tensor(jaw, **like)
    p.eye_pose = torch.as_tensor(eyes, **like)
    with torch.no_grad():
        v = body(p, validate=False).vertices[:, face.index].double()
    err = np.linalg.norm((v.cpu().numpy() - face.rest - target).reshape(len(target), -1), axis=1)
    return err / np.maximum(np.linalg.norm(target.reshape(len(target), -1), axis=1), 1e-12)


def fit_face_map(
    body: BodyModel,
    anny: BodyModel | None = None,
    anny_face: "AnnyFace | None" = None,
    jaw_actions: tuple[str, ...] = JAW_ACTIONS,
) -> SMPLXFaceMap:
    """Fit the ARKit → SMPL-X map of ``body`` through ``anny`` (or its precomputed
    :func:`anny_face_actions`); no cache (see :func:`smplx_face_map`).  ``jaw_actions``: the
    actions also tried as a jaw rotation."""
    if anny_face is None:
        if anny is None:
            raise BodyModelError("fit_face_map needs the Anny body model or its face actions")
        anny_face = anny_face_actions(anny)
    face = smplx_face(body)
    scale, offset = align_heads(anny_face.eye_centres, face.eye_joints)
    disp, distance = transfer_displacements(anny_face, face.rest, scale, offset)
    solver = _ridge_solver(face.basis)
    labels = anny_face.labels
    a = len(labels)
    rms = np.sqrt((disp**2).sum(-1).mean(-1))
    eye_angle = np.linalg.norm(anny_face.eye_rotations, axis=-1)
    moves_face = rms >= MIN_DISPLACEMENT
    moves_eyes = eye_angle.max(1) >= MIN_EYE_ANGLE
    # ψ alone (eyes rotated as Anny's): the least-squares solution, checked through the model
    expression = (solver @ disp.reshape(a, -1).T) * moves_face
    eyes = anny_face.eye_rotations.reshape(a, 6).T * moves_eyes
    jaw = np.zeros((3, a))
    residual = np.ones(a)
    fitted = np.nonzero(moves_face)[0]
    if len(fitted):
        residual[fitted] = _residuals(body, face, disp[fitted], expression[:, fitted].T,
                                      np.zeros((len(fitted), 3)), eyes[:, fitted].T)  # fmt: skip
    expression_residual = residual.copy()
    targets = [("eyes+" if e else "") + "expression" if f else ("eyes" if e else "rest")
               for f, e in zip(moves_face, moves_eyes, strict=True)]  # fmt: skip
    # jaw actions: a jaw rotation + ψ where that reproduces the displacement better
    for k in [labels.index(n) for n in jaw_actions if n in labels]:
        if not moves_face[k]:
            continue
        jaw_k, psi_k = _fit_jaw(body, face, solver, disp[k])
        res_k = _residuals(body, face, disp[k : k + 1], psi_k[None], jaw_k[None],
                           eyes[:, k][None])[0]  # fmt: skip
        if res_k < residual[k] - 0.01 and np.linalg.norm(jaw_k) < np.radians(45):
            expression[:, k], jaw[:, k], residual[k] = psi_k, jaw_k, res_k
            targets[k] = "jaw+expression"
    return SMPLXFaceMap(
        labels=labels, expression=expression, jaw=jaw, eyes=eyes, residual=residual,
        expression_residual=expression_residual, displacement_mm=rms * 1000,
        eye_degrees=np.degrees(eye_angle), eye_fit_mm=anny_face.eye_fit_mm, targets=targets,
        scale=scale, offset=offset,
        transfer_mm=np.array([distance.mean(), np.percentile(distance, 95), distance.max()]) * 1000,
    )  # fmt: skip
