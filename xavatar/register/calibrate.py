"""Where the detector's landmarks sit on the body model, learned from the detector itself.

A detector's "elbow" or "mouth corner" is not a joint or a vertex of any body model; hand-made
tables of vertex ids carry a 5–15 mm definition mismatch (shared/reference/registration.md).
Instead the canonical body is rendered from the registration's own camera rig, the detector
runs on those renders, the landmarks are triangulated, and each one is written as a convex
combination of nearby body vertices and joints (:func:`xavatar.fitting.landmarks.fit_regressor`).
The result is cached per body model, shape and detector.
"""

import hashlib
import io as _io

import numpy as np
import torch

from xavatar.body.base import BodyModel
from xavatar.errors import RegistrationError
from xavatar.fitting.landmarks import LandmarkRegressor, fit_regressor
from xavatar.io import cache_dir
from xavatar.register.detect import LANDMARK_GROUPS, LANDMARKS, Detector
from xavatar.register.locate import locate_landmarks
from xavatar.register.views import render_views, view_cameras

#: Bump when the calibration procedure changes (invalidates cached regressors).  2: MSAC +
#: IRLS triangulation, depth gate on the face only.  4: smooth shading of the views (one ring).
CALIBRATION_VERSION = 4
#: Views of the canonical body used for calibration (more than a registration uses).
CALIBRATION_VIEWS = 12


def _key(body: BodyModel, detector: Detector, views: int, image_height: int) -> str:
    h = hashlib.sha256()
    h.update(f"{CALIBRATION_VERSION}|{body.name}|{detector.name}|{views}|{image_height}|".encode())
    h.update("|".join(LANDMARKS).encode())
    h.update(body.canonical_vertices.detach().cpu().numpy().astype(np.float32).tobytes())
    return h.hexdigest()[:24]


def calibrate_landmarks(
    body: BodyModel,
    detector: Detector,
    views: int = CALIBRATION_VIEWS,
    image_height: int = 960,
    use_cache: bool = True,
) -> tuple[LandmarkRegressor, dict]:
    """The detector's landmarks on ``body`` → (regressor over all :data:`LANDMARKS`, report).

    Landmarks the detector does not find on the canonical body get zero weight rows pointing
    at vertex 0 and are listed in ``report["missing"]``; the fit then ignores them."""
    path = cache_dir() / "landmarks" / f"{_key(body, detector, views, image_height)}.npz"
    if use_cache and path.is_file():
        with np.load(path, allow_pickle=False) as data:
            reg = LandmarkRegressor.from_dict(dict(data))
            report = {"cached": str(path), "missing": [str(n) for n in data["missing"]]}
        return reg, report
    with torch.no_grad():
        cano = body.canonical()
    vertices = cano.vertices[0].cpu().numpy().astype(np.float64)
    joints = cano.joints[0].cpu().numpy().astype(np.float64)
    faces = body.faces.cpu().numpy()
    cameras = view_cameras(vertices, count=views, image_height=image_height,
                           image_width=round(image_height * 9 / 16))  # fmt: skip
    located = locate_landmarks(render_views(vertices, faces, cameras), cameras, detector, vertices)
    found = np.isfinite(located.points).all(1)
    if not found[LANDMARK_GROUPS["body"]].any():
        raise RegistrationError(
            f"{detector.name} found no body landmarks on renders of the canonical {body.name} "
            "body; cannot calibrate the landmark definitions"
        )
    points = np.where(found[:, None], located.points, vertices[0])
    reg = fit_regressor(list(LANDMARKS), points, vertices, joints)
    reg.weight[~torch.from_numpy(found)] = 0.0
    missing = [n for n, ok in zip(LANDMARKS, found, strict=True) if not ok]
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = _io.BytesIO()
    np.savez(buf, **reg.to_dict(), missing=np.asarray(missing, dtype=str))
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    report = {"missing": missing, "located": located.report,
              "residual_mm": round(float(reg.residual[found].mean() * 1000), 3)}  # fmt: skip
    return reg, report


def recalibrate_landmarks(
    body: BodyModel,
    regressor: LandmarkRegressor,
    located: list[np.ndarray],
    bone_transforms: torch.Tensor,
    shape: torch.Tensor | None = None,
    min_frames: int = 2,
) -> tuple[LandmarkRegressor, dict]:
    """The landmark definitions re-made from a subject's own fitted frames.

    The canonical calibration is made on renders of the bare body in the star pose; on a
    clothed person in other poses the detector's hip or shoulder sits centimetres from there
    (a skirt moves the hips), the same way in every frame, and that bias pulls every fit.  As
    MoSh estimates marker offsets from the fits themselves: each frame's triangulated
    landmarks ``located`` (B × (L, 3), NaN = not found) are carried back to the canonical pose
    with the inverse blended transform of the landmark's nearest canonical vertex under that
    frame's fit (``bone_transforms`` (B, J, 4, 4), canonical → posed), the per-landmark median
    over the frames is the new canonical point, and the regressor is fitted to it again.
    Landmarks seen in fewer than ``min_frames`` frames, and uncalibrated ones, keep their
    rows.  → (regressor, report with the mean shift of the definitions in mm)."""
    from scipy.spatial import cKDTree

    with torch.no_grad():
        cano = body.canonical(shape)
        now = regressor(cano.vertices, cano.joints)[0].cpu().numpy().astype(np.float64)
    vertices = cano.vertices[0].cpu().numpy().astype(np.float64)
    joints = cano.joints[0].cpu().numpy().astype(np.float64)
    _, nearest = cKDTree(vertices).query(now)
    weights = body.skinning_weights.detach().cpu().numpy().astype(np.float64)[nearest]  # (L, J)
    transforms = bone_transforms.detach().cpu().numpy().astype(np.float64)
    carried = []
    for points, g in zip(located, transforms, strict=True):
        blend = np.einsum("lj,jab->lab", weights, g)  # (L, 4, 4)
        found = np.isfinite(points).all(1)
        p = np.concatenate([np.nan_to_num(points), np.ones((len(points), 1))], 1)
        c = np.einsum("lab,lb->la", np.linalg.inv(blend), p)[:, :3]
        c[~found] = np.nan
        carried.append(c)
    stack = np.stack(carried)
    seen = np.isfinite(stack).all(2).sum(0) >= min_frames
    keep = seen & (regressor.weight.sum(1) > 0).cpu().numpy()
    median = np.where(keep[:, None], np.nanmedian(np.where(keep[None, :, None], stack, 0.0),
                                                  axis=0), now)  # fmt: skip
    fitted = fit_regressor(regressor.names, median, vertices, joints)
    k = torch.from_numpy(keep)[:, None]
    new = LandmarkRegressor(regressor.names, torch.where(k, fitted.index, regressor.index),
                            torch.where(k, fitted.weight, regressor.weight),
                            np.where(keep, fitted.residual, regressor.residual))  # fmt: skip
    shift = np.linalg.norm(median - now, axis=1)[keep] * 1000
    report = {"frames": len(located), "landmarks": int(keep.sum()),
              "shift_mm_mean": round(float(shift.mean()), 2) if len(shift) else None,
              "shift_mm_median": round(float(np.median(shift)), 2) if len(shift) else None,
              }  # fmt: skip
    return new, report
