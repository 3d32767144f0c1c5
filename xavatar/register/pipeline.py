"""``xavatar register``: fit the body model to every scan of a subject (SPEC §9, seed §1).

Per frame: render the scan from a ring of virtual cameras → 2D landmarks per view (a pluggable
:class:`~xavatar.register.detect.Detector`, MediaPipe Holistic by default) → hand-view filter →
confidence-weighted DLT with outlier views dropped → staged fit (:mod:`xavatar.fitting.fit`):
global orientation + translation, body pose, scan surface, hands, face + expression.  The
shape is estimated once (from ``--shape-from``, a minimally clothed take of the same person,
else from the first frames) and then frozen; each frame starts from the previous one.

The output is a complete subject in the input's layout (scans hard-linked or copied, the shape
in ``body_model.json`` / ``mean_shape_smplx.npy``, per-frame parameter files and registration
meshes) on which ``xavatar train`` runs unchanged, plus ``register_report.json``.
"""

import json
import logging
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from xavatar.body import create_body_model
from xavatar.body.base import BodyModel
from xavatar.data.meshes import MESH_SUFFIXES, read_colored_mesh, vertex_color_atlas
from xavatar.data.params import params_to_file_dicts
from xavatar.data.xhumans import (
    SPLITS,
    SUBJECT_FORMAT,
    SUBJECT_FORMAT_VERSION,
    Take,
    read_scan_pkl,
    write_atlas_pkl,
    write_params_pkl,
    write_scan_pkl,
)
from xavatar.errors import DataError, RegistrationError
from xavatar.fitting.fit import (
    FitState,
    Fitter,
    ScanTarget,
    Stage,
    clothing_thickness,
    thickness_bins,
)
from xavatar.fitting.hands import finger_chains, search_finger_curls
from xavatar.fitting.landmarks import LandmarkRegressor
from xavatar.fitting.poser import Poser
from xavatar.io import require_empty_dir
from xavatar.progress import Progress
from xavatar.register.config import RegisterConfig
from xavatar.register.detect import LANDMARK_GROUPS, LANDMARKS, Detector
from xavatar.register.locate import Located, locate_landmarks
from xavatar.register.views import render_views, view_cameras

log = logging.getLogger(__name__)
_MESH_RE = re.compile(r"^mesh-f(\d+)\.pkl$")
#: Torso landmarks for the rigid initialisation (Kabsch).
TORSO = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")


def _stages(
    scale: float,
    hand_weight: float = 3.0,
    hand_surface: float = 0.0,
    surface_landmarks: float = 1.0,
    clothing_sigma_cm: float | None = None,
    face_landmark_weight: float = 3.0,
    face_surface: float = 0.0,
    face_iterations: float = 1.0,
    detail_scale: float | None = None,
) -> list[Stage]:
    """The per-frame schedule (seed Tab. 5 in spirit; weights per cm² and rad²).

    ``hand_weight``: the hand landmarks' weight in the hands and face stages;
    ``hand_surface``: the hand-region Chamfer weight there (see :class:`Stage`);
    ``surface_landmarks``: scale of every landmark weight in the stages that also fit the scan
    (see :attr:`RegisterConfig.surface_landmark_weight`); ``clothing_sigma_cm``: their
    clothing-side robust scale (:attr:`Stage.clothing_sigma_cm`); ``face_landmark_weight``:
    the face landmarks' weight in the face stage (before ``surface_landmarks``);
    ``face_surface``: the face-region Chamfer weight there; ``face_iterations``: a factor on
    the face stage's length (:attr:`RegisterConfig.cold_face_iterations`); ``detail_scale``:
    the hands, face and expression stages' scale (default ``scale``; see
    :attr:`RegisterConfig.warm_detail_iterations`)."""

    def n(k: int) -> int:  # L-BFGS outer steps (each up to 10 iterations)
        return max(1, round(k * scale))

    def d(k: int) -> int:
        return max(1, round(k * (scale if detail_scale is None else detail_scale)))

    body, hands, face = {"body": 1.0}, {"left_hand": 1.0, "right_hand": 1.0}, {"face": 1.0}
    allpts = {**body, **hands, **face}
    late = {"body": 1.0, "left_hand": hand_weight, "right_hand": hand_weight}
    pose_free = ("global", "transl", "body")

    def weak(groups: dict[str, float]) -> dict[str, float]:
        return {g: w * surface_landmarks for g, w in groups.items()}

    return [
        Stage("global", ("global", "transl"), n(3), 0.03, body, sigma_cm=30),
        Stage("body", (*pose_free, "left_hand", "right_hand"), n(8), 0.03, allpts, sigma_cm=20,
              pose_prior=1e-2),
        Stage("surface", (*pose_free, "left_hand", "right_hand"), n(10), 0.01, weak(allpts),
              scan_to_body=2.0, body_to_scan=1.0, clothing_sigma_cm=clothing_sigma_cm,
              sigma_cm=3, pose_prior=1e-3, penetration=0.1),
        Stage("hands", (*pose_free, "left_hand", "right_hand"), d(6), 0.01,
              weak({**late, "face": 1.0}), scan_to_body=2.0, hand_surface=hand_surface,
              body_to_scan=1.0, clothing_sigma_cm=clothing_sigma_cm, sigma_cm=2,
              pose_prior=1e-3, hand_prior=1e-3, penetration=0.1),
        Stage("face", (*pose_free, "left_hand", "right_hand", "jaw", "eyes", "expression"),
              max(1, round(d(6) * face_iterations)),
              0.01, weak({**late, "face": face_landmark_weight}), hand_surface=hand_surface,
              face_surface=face_surface, scan_to_body=2.0, body_to_scan=1.0,
              clothing_sigma_cm=clothing_sigma_cm, sigma_cm=2, pose_prior=1e-3,
              hand_prior=1e-3, expression_prior=1e-3),
        # the face alone, against its own terms: in the face stage the expression converges
        # slowly beside the whole pose (4 frames of a test take from a strong expression:
        # face 3.1 / 2.2 / 1.4 / 0.8 mm → 2.6 / 2.0 / 1.0 / 0.4), and without the surface
        # terms over the whole body this stage costs half the face stage's time
        Stage("expression", ("jaw", "eyes", "expression"), d(6), 0.01,
              weak({"face": face_landmark_weight}), face_surface=face_surface,
              sigma_cm=2, expression_prior=1e-3),
    ]  # fmt: skip


def _shape_stages(scale: float) -> list[Stage]:
    """One round of shape estimation: pose and shape together against the surface.

    Measured on the minimal synthetic subject (issue 13), from the same start, 8 rounds:
    alternating pose-only, shape-only and joint stages ended 14.0 mm (canonical mean vertex
    distance) from the true shape, one joint stage of the same total length 8.3 mm — pose
    and shape are coupled (stature against bent limbs), so alternating crawls."""

    def n(k: int) -> int:
        return max(1, round(k * scale))

    pose = ("global", "transl", "body", "left_hand", "right_hand")
    # the shape is read off the surface.  Landmarks only keep the pose in its basin: their
    # definitions carry ~2 cm of detector bias (23 mm mean on the body joints of the true
    # fit), which at weight 0.2 outweighed the whole surface term and pulled the shape off.
    groups = {"body": 0.02, "left_hand": 0.02, "right_hand": 0.02, "face": 0.02}
    # one-sided: clothing outside the body stops pulling it outwards (skirt subject: posed
    # vertex error of the shape frames 31 → 9 mm; no change on bare skin)
    surface = {"scan_to_body": 2.0, "body_to_scan": 1.0, "sigma_cm": 3, "pose_prior": 1e-3,
               "shape_prior": 1e-3, "clothing_sigma_cm": 1.0}  # fmt: skip
    return [Stage("shape_joint", (*pose, "shape"), n(18), 0.01, groups, **surface)]


# ---- input -----------------------------------------------------------------------------------


@dataclass
class InputTake:
    """A take to register: X-Humans scans (``meshes_pkl/``) or, with ``files``, plain mesh files
    (frame i = the i-th file in name order)."""

    split: str
    path: Path
    frames: list[int]
    files: list[Path] | None = None

    def take(self) -> Take:
        return Take(self.path, self.split, self.frames, "NONE")


@dataclass
class FrameTarget:
    """What one frame is fitted to: its triangulated landmarks, its scan's surface samples,
    and the seconds they took (:meth:`Registrar.frame_target`)."""

    located: Located
    scan: ScanTarget
    seconds: float


def _mesh_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)


def find_takes(root: Path) -> list[InputTake]:
    """The takes of a folder of scans: the X-Humans layout (``train|test/TakeN/meshes_pkl``), or
    plain ``.ply`` / ``.obj`` meshes in ``train|test/TAKE/``, in ``TAKE/`` folders (train
    takes) or directly in ``root`` (one train take, ``Take1``)."""
    if not root.is_dir():
        raise DataError(f"--data {root} does not exist or is not a folder")
    takes = []
    splits = [s for s in SPLITS if (root / s).is_dir()]
    if not splits:  # a plain folder: TAKE/ subfolders or the meshes themselves
        subs = [p for p in sorted(root.iterdir()) if p.is_dir() and _mesh_files(p)]
        if _mesh_files(root):
            return [InputTake("train", root / "Take1", list(range(1, len(_mesh_files(root)) + 1)),
                              _mesh_files(root))]  # fmt: skip
        takes = [InputTake("train", p, list(range(1, len(_mesh_files(p)) + 1)), _mesh_files(p))
                 for p in subs]  # fmt: skip
    for split in splits:
        for take_dir in sorted(p for p in (root / split).iterdir() if p.is_dir()):
            meshes = take_dir / "meshes_pkl"
            if not meshes.is_dir():
                files = _mesh_files(take_dir)
                if files:
                    takes.append(InputTake(split, take_dir, list(range(1, len(files) + 1)), files))
                    continue
                raise DataError(f"{take_dir}: missing meshes_pkl/ folder (or .ply/.obj meshes)")
            frames = sorted(int(m.group(1)) for p in meshes.iterdir()
                            if (m := _MESH_RE.match(p.name)))  # fmt: skip
            if not frames:
                raise DataError(f"{meshes}: an empty take (no mesh-fXXXXX.pkl scans)")
            takes.append(InputTake(split, take_dir, frames))
    if not takes:
        raise DataError(
            f"{root} has no takes: expected train|test/TakeN/meshes_pkl/ scans (X-Humans layout) "
            "or folders of .ply/.obj meshes"
        )
    return takes


def _load_scan(take: InputTake, frame: int):
    """(ScanMesh, vertex colours or None) of one frame."""
    if take.files is not None:
        scan, colors = read_colored_mesh(take.files[frame - 1])
        source = take.files[frame - 1]
    else:
        t = take.take()
        source = t.mesh_file(frame)
        scan = read_scan_pkl(source)  # DataError on corrupt files
        colors = t.scan_colors(frame, scan)
    if len(scan.faces) == 0 or len(scan.vertices) < 100:
        raise DataError(f"{source}: not a usable mesh ({len(scan.vertices)} vertices, "
                        f"{len(scan.faces)} faces)")  # fmt: skip
    return scan, colors


def _write_scan(take: InputTake, frame: int, dst: Path, scan, colors) -> None:
    """The frame's scan in the output take: linked from an X-Humans input, converted (pkl +
    one-texel-per-vertex atlas) from a plain mesh."""
    meshes = dst / "meshes_pkl"
    if take.files is None:
        src = take.take()
        _link_or_copy(src.mesh_file(frame), meshes / src.mesh_file(frame).name)
        if src.atlas_file(frame).is_file():
            _link_or_copy(src.atlas_file(frame), meshes / src.atlas_file(frame).name)
        return
    meshes.mkdir(parents=True, exist_ok=True)
    if colors is not None:
        uvs, atlas = vertex_color_atlas(colors)
        scan = replace(scan, uvs=uvs)
        write_atlas_pkl(meshes / f"atlas-f{frame:05d}.pkl", atlas)
    write_scan_pkl(meshes / f"mesh-f{frame:05d}.pkl", scan)


# ---- the registration ---------------------------------------------------------------------------


class Registrar:
    """Registers scans to one body model with one detector (see the module docstring)."""

    def __init__(
        self,
        body: BodyModel,
        detector: Detector,
        regressor: LandmarkRegressor,
        config: RegisterConfig,
    ) -> None:
        self.body, self.detector, self.regressor, self.config = body, detector, regressor, config
        self.groups = {g: np.asarray(idx) for g, idx in LANDMARK_GROUPS.items()}
        self.torso = np.array([LANDMARKS.index(n) for n in TORSO])
        self.bounds = (0.0, 1.0) if body.name == "anny" else (-5.0, 5.0)
        self.shape = body.subject_shape[0].detach().clone()
        self.fingers = finger_chains(body) if config.finger_search else {}
        self._build(self.shape)
        #: per-frame clothing depths (V,) of the frames fitted so far (clothing_thickness)
        self._depths: list[np.ndarray] = []
        self._bins = thickness_bins(body) if config.clothing_thickness else None
        #: the last fitted frame's landmarks (what :meth:`recalibrate` learns from)
        self.last_located: Located | None = None

    def _build(self, shape: torch.Tensor) -> None:
        step = 0.05 if self.body.name == "anny" else 1.0
        self.poser = Poser(self.body, shape=shape, shape_step=step)
        self.fitter = Fitter(self.body, self.poser, self.regressor, self.groups,
                             shape_bounds=self.bounds)  # fmt: skip

    def locate(self, vertices, faces, colors) -> Located:
        c = self.config
        cams = view_cameras(vertices, count=c.views, image_height=c.image_height,
                            image_width=round(c.image_height * 9 / 16))  # fmt: skip
        start = time.perf_counter()
        renders = render_views(vertices, faces, cams, vertex_colors=colors)
        located = locate_landmarks(renders, cams, self.detector, vertices, c.iou_threshold,
                                   c.max_error_px)
        rep = located.report
        spent = time.perf_counter() - start - rep["seconds_detect"] - rep["seconds_triangulate"]
        rep["seconds_render"] = round(spent, 3)
        return located

    def _targets(self, located: list[Located]) -> tuple[torch.Tensor, torch.Tensor]:
        pts = torch.from_numpy(np.stack([lc.points for lc in located])).float()
        conf = torch.from_numpy(np.stack([lc.confidence for lc in located])).float()
        conf = conf * (self.regressor.weight.sum(1) > 0).float()  # uncalibrated landmarks
        return pts, conf

    def estimate_shape(self, scans: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> dict:
        """Fit the shape to a few frames jointly (then frozen) → report."""
        start = time.perf_counter()
        located = [self.locate(v, f, c) for v, f, c in scans]
        targets, conf = self._targets(located)
        self._require_body(located, "shape estimation")
        surfaces = [ScanTarget.from_mesh(v, f, self.config.surface_samples) for v, f, _ in scans]
        state = self.fitter.align(self.fitter.initial_state(len(scans)), targets, conf, self.torso)
        state, log = self.fitter.run(state, _stages(self.config.iterations)[:2], targets, conf)
        logs = [log]
        previous = float("inf")
        for _ in range(self.config.shape_rounds):
            state, log = self.fitter.run(state, _shape_stages(self.config.iterations), targets,
                                         conf, surfaces)  # fmt: skip
            logs.append(log)
            shape = (self.poser.shape_center + state.shape_offset).clamp(*self.bounds)
            self.shape = shape.detach().clone()
            self._build(self.shape)  # re-linearise around the new shape
            state = replace(state, shape_offset=torch.zeros_like(state.shape_offset))
            energy = log[-1]["energy_end"]
            # converged: the round gained less than the tolerance (three fixed rounds stopped
            # while the energy still fell by a third per round, 13 mm short on the stature)
            if energy > previous * (1.0 - self.config.shape_tolerance):
                break
            previous = energy
        return {"shape": [round(float(s), 5) for s in self.shape], "frames": len(scans),
                "stages": logs, "seconds": round(time.perf_counter() - start, 2)}  # fmt: skip

    def _require_body(self, located: list[Located], what: str) -> None:
        body_idx = self.groups["body"]
        if all(not np.isfinite(lc.points[body_idx]).all(1).any() for lc in located):
            raise RegistrationError(
                f"no person found in any view of the {what} scans ({self.detector.name} "
                "detected no body landmarks)"
            )

    def frame_target(self, vertices, faces, colors) -> "FrameTarget":
        """One scan's landmarks (rendered views → detector → triangulation) and surface
        samples: what a frame is fitted to, kept so that a frame can be fitted again."""
        start = time.perf_counter()
        located = self.locate(vertices, faces, colors)
        self._require_body([located], "frame's")
        scan = ScanTarget.from_mesh(vertices, faces, self.config.surface_samples)
        return FrameTarget(located, scan, time.perf_counter() - start)

    def fit_frame(
        self, vertices, faces, colors, previous: FitState | None
    ) -> tuple[FitState, dict]:
        """Register one scan; ``previous`` (the last frame's fit) is the starting point."""
        return self.fit_target(self.frame_target(vertices, faces, colors), previous)

    def fit_target(
        self,
        target: "FrameTarget",
        previous: FitState | None,
        clothing: bool = True,
        warm_iterations: float | None = None,
    ) -> tuple[FitState, dict]:
        """Fit one frame's :class:`FrameTarget` from ``previous`` (None: a cold start);
        ``clothing``: add the fit's clothing depths to the thickness estimate (off for a
        frame fitted again); ``warm_iterations``: the stages' scale from ``previous``
        (default :attr:`RegisterConfig.warm_iterations`)."""
        located, scan = target.located, target.scan
        self.last_located = located
        targets, conf = self._targets([located])
        t_fit = time.perf_counter()
        c = self.config
        scale = detail = c.iterations
        if previous is None:
            state = self.fitter.align(self.fitter.initial_state(1), targets, conf, self.torso)
        else:
            state = previous.detach()
            scale *= c.warm_iterations if warm_iterations is None else warm_iterations
            detail *= c.warm_detail_iterations if warm_iterations is None else warm_iterations
        stages = self._frame_stages(scale, cold=previous is None, detail=detail)
        split = [s.name for s in stages].index("hands")
        state, log = self.fitter.run(state, stages[:split], targets, conf, [scan])
        if self.fingers:
            t_search = time.perf_counter()
            rotations, found = search_finger_curls(
                self.fitter, state.rotations, state.transl, state.expression,
                state.shape_offset, scan.points, self.fingers,
            )  # fmt: skip
            state.rotations = rotations
            log.append({"stage": "finger_search", **found,
                        "seconds": round(time.perf_counter() - t_search, 3)})  # fmt: skip
        state, late = self.fitter.run(state, stages[split:], targets, conf, [scan])
        log += late
        if clothing and c.clothing_thickness:
            state, log = self._fit_in_clothing(state, stages, targets, conf, scan, log)
        with torch.no_grad():
            v, j = self.fitter.pose(state)
            lm = self.regressor(v, j)[0].numpy()
        err = np.linalg.norm(lm - located.points, axis=1) * 1000
        seconds_fit = time.perf_counter() - t_fit
        report = {
            **located.report,
            "landmark_error_mm": {g: _nanmean(err[idx]) for g, idx in self.groups.items()},
            "stages": log,
            "seconds_fit": round(seconds_fit, 3),
            "seconds": round(seconds_fit + target.seconds, 3),
        }
        return state, report

    def _frame_stages(self, scale: float, cold: bool, detail: float | None = None) -> list[Stage]:
        c = self.config
        return _stages(scale, c.hand_landmark_weight, c.hand_surface, c.surface_landmark_weight,
                       c.clothing_sigma_cm, c.face_landmark_weight, c.face_surface,
                       c.cold_face_iterations if cold else 1.0, detail)  # fmt: skip

    def frame_energy(self, state: FitState, target: "FrameTarget") -> float:
        """The face stage's energy (every landmark, surface and prior term of a frame) of
        ``state`` against ``target``, under the current clothing thickness."""
        face = next(s for s in self._frame_stages(1.0, cold=False) if s.name == "face")
        targets, conf = self._targets([target.located])
        return self.fitter.evaluate(state, face, targets, conf, [target.scan])

    def refit_backward(
        self, targets: list["FrameTarget"], states: list[FitState], reports: list[dict]
    ) -> None:
        """Fit frames ``len(targets) - 2`` … 0 of a take again, each from the (kept) fit of
        the frame after it, and keep the refit where its :meth:`frame_energy` is lower;
        ``states`` and ``reports`` (the take's fits so far) are updated in place (see
        :attr:`RegisterConfig.backward_frames`)."""
        for k in range(len(targets) - 2, -1, -1):
            state, report = self.fit_target(targets[k], states[k + 1], clothing=False,
                                            warm_iterations=self.config.backward_iterations)
            forward, backward = (self.frame_energy(s, targets[k]) for s in (states[k], state))
            entry = {"energy_forward": forward, "energy_backward": backward,
                     "kept": "backward" if backward < forward else "forward",
                     "seconds": report["seconds_fit"]}  # fmt: skip
            spent = reports[k]["seconds"] + report["seconds_fit"]  # both fits, one detection
            if backward < forward:
                states[k], reports[k] = state, {**report, "forward": reports[k]}
            reports[k].update(backward=entry, seconds=round(spent, 3))

    def _fit_in_clothing(self, state, stages, targets, conf, scan, log):
        """Add this frame's clothing depths to the thickness estimate; the first frame, fitted
        without one, is fitted again with it and its depths replaced by the refit's (see
        :func:`clothing_thickness`)."""
        first = self.fitter.clothing_thickness is None
        self._add_depths(state, scan)
        if first:
            t_refit = time.perf_counter()
            surface = [s for s in stages if s.scan_to_body > 0]
            state, again = self.fitter.run(state, surface, targets, conf, [scan])
            log += [{**e, "stage": e["stage"] + "_in_clothing"} for e in again]
            log.append({"stage": "refit_in_clothing",
                        "seconds": round(time.perf_counter() - t_refit, 3)})  # fmt: skip
            self._depths.pop()  # the fit without a thickness: off-centre
            self._add_depths(state, scan)
        return state, log

    def _add_depths(self, state: FitState, scan: ScanTarget) -> None:
        """Record the fitted body's clothing depths and update the fitter's thickness."""
        with torch.no_grad():
            v, _ = self.fitter.pose(state)
        self._depths.append(self.fitter.clothing_depth(v[0], scan))
        t = clothing_thickness(np.stack(self._depths), self._bins)
        self.fitter.clothing_thickness = torch.from_numpy(t).float()

    def recalibrate(self, scans: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> dict:
        """Re-make the landmark definitions from this subject's own fits of ``scans``
        (consecutive frames, each started from the previous one; see
        :func:`~xavatar.register.calibrate.recalibrate_landmarks`), then start the per-frame
        fits afresh → report."""
        from xavatar.register.calibrate import recalibrate_landmarks

        start = time.perf_counter()
        previous, located, transforms = None, [], []
        for v, f, c in scans:
            previous, _ = self.fit_frame(v, f, c, previous)
            located.append(self.last_located.points)
            with torch.no_grad():
                transforms.append(self.body(self.params(previous)).bone_transforms)
        self.regressor, report = recalibrate_landmarks(
            self.body, self.regressor, located, torch.cat(transforms), self.shape
        )
        self._build(self.shape)  # the fitter reads the new definitions; no thickness yet
        self._depths = []
        return {**report, "seconds": round(time.perf_counter() - start, 2)}

    def params(self, state: FitState):
        p = self.poser.params_of(state.rotations, state.transl, state.expression)
        p.shape = self.shape.reshape(1, -1).expand(p.batch_size, -1).to(p.body_pose)
        return p


def _nanmean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return round(float(x.mean()), 3) if len(x) else None


def _smplx_gender(body_model_dir, gender: str) -> str:
    """The subject's gendered SMPL-X model if its file is there, else the neutral one."""
    from xavatar.body.smplx_backend import find_smplx_file
    from xavatar.errors import BodyModelError

    if gender == "neutral":
        return gender
    try:
        find_smplx_file(body_model_dir, gender)
        return gender
    except BodyModelError:
        log.warning("register: no %s SMPL-X model in %s; using the neutral one", gender,
                    body_model_dir)  # fmt: skip
        return "neutral"


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists() or dst.is_symlink():  # an earlier registration in OUT (--force)
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _subject_files(out: Path, body: BodyModel, shape: np.ndarray, gender: str) -> None:
    if body.name == "anny":
        import anny

        meta = {
            "format": SUBJECT_FORMAT, "version": SUBJECT_FORMAT_VERSION, "body_model": "anny",
            "shape": [float(s) for s in shape], "gender": gender,
            "anny_version": anny.__version__, "rig": "anny-jaw-105", "params_dir": "ANNY",
            "frame": "xavatar (metres, Y up, +Z forward)", "registered_by": "xavatar register",
        }  # fmt: skip
        (out / "body_model.json").write_text(json.dumps(meta, indent=1))
    else:
        np.save(out / "mean_shape_smplx.npy", shape.astype(np.float32))
    (out / "gender.txt").write_text(gender + "\n")


def register_subject(
    data: str | Path,
    out: str | Path,
    body: str = "anny",
    body_model_dir: str | Path | None = None,
    config: RegisterConfig | None = None,
    detector: Detector | None = None,
    regressor: LandmarkRegressor | None = None,
    shape_from: str | Path | None = None,
    frames: list[int] | None = None,
    force: bool = False,
) -> dict:
    """Register every scan of ``data`` into a new subject folder ``out`` → the report.

    ``detector`` defaults to MediaPipe Holistic, ``regressor`` to the detector's calibration on
    the body model (:func:`~xavatar.register.calibrate.calibrate_landmarks`); ``frames``
    restricts every take to those frame ids."""
    config = config or RegisterConfig()
    data, out = Path(data), Path(out)
    takes = find_takes(data)
    if frames is not None:
        takes = [replace(t, frames=[f for f in t.frames if f in set(frames)]) for t in takes]
        takes = [t for t in takes if t.frames]
        if not takes:
            raise DataError(f"none of the frames {frames[:5]} exists in {data}")
    if out.resolve() == data.resolve() or data.resolve() in out.resolve().parents:
        raise DataError("--out must not be inside --data (nothing is written into the input)")
    require_empty_dir(out, force, "pass --force to write the registered subject into it anyway")
    gender_file = data / "gender.txt"
    gender = gender_file.read_text().strip() if gender_file.is_file() else "neutral"
    if gender not in ("male", "female", "neutral"):
        raise DataError(f"{gender_file}: expected male, female or neutral, got {gender!r}")
    # shape: from the minimally clothed subject if given, else the first frames of the input
    shape_src = find_takes(Path(shape_from)) if shape_from is not None else takes
    picks = [(t, f) for t in shape_src for f in t.frames][: max(1, config.shape_frames)]
    if len(picks) > 1:  # spread over the takes' frames rather than the first few
        pool = [(t, f) for t in shape_src for f in t.frames]
        picks = [pool[i] for i in np.linspace(0, len(pool) - 1, len(picks)).round().astype(int)]
    scans = []
    for t, f in picks:
        scan, colors = _load_scan(t, f)
        scans.append((scan.vertices.astype(np.float64), scan.faces, colors))
    kwargs = {"gender": _smplx_gender(body_model_dir, gender)} if body == "smplx" else {}
    model = create_body_model(body, body_model_dir, **kwargs)
    if detector is None:
        from xavatar.register.detect import MediapipeDetector

        detector = MediapipeDetector()
    calibration = {}
    if regressor is None:
        from xavatar.register.calibrate import calibrate_landmarks

        regressor, calibration = calibrate_landmarks(model, detector)
    registrar = Registrar(model, detector, regressor, config)
    start = time.perf_counter()
    shape_report = registrar.estimate_shape(scans)
    recal_report = None
    if config.recalibrate_frames > 0:  # the first frames of the first take, in order
        t0 = takes[0]
        first = [_load_scan(t0, f) for f in t0.frames[: config.recalibrate_frames]]
        recal_report = registrar.recalibrate(
            [(s.vertices.astype(np.float64), s.faces, c) for s, c in first]
        )
    out.mkdir(parents=True, exist_ok=True)
    sub = "ANNY" if body == "anny" else "SMPLX"
    shaped = create_body_model(body, body_model_dir, shape=registrar.shape, **kwargs)
    _subject_files(out, shaped, registrar.shape.numpy(), gender)
    frames_report = []
    total = sum(len(t.frames) for t in takes)
    bar = Progress(desc="register", total=total, unit="frame")
    for t in takes:
        dst = out / t.split / t.path.name
        head = config.backward_frames + 1  # the frames swept backwards once all are fitted
        states, reports, kept = [], [], []  # kept: the targets of the take's first frames
        for i, f in enumerate(t.frames):
            scan, colors = _load_scan(t, f)
            target = registrar.frame_target(scan.vertices.astype(np.float64), scan.faces, colors)
            state, rep = registrar.fit_target(target, states[-1] if states else None)
            states.append(state)
            reports.append(rep)
            _write_scan(t, f, dst, scan, colors)
            if i < head:
                kept.append(target)
                if len(kept) == head:
                    registrar.refit_backward(kept, states, reports)
                    kept = []
            bar.update(1)
        if kept:  # a take shorter than the sweep: sweep what it has
            registrar.refit_backward(kept, states, reports)
        for f, state, rep in zip(t.frames, states, reports, strict=True):
            params = registrar.params(state)
            stem = dst / sub / f"mesh-f{f:05d}_{sub.lower()}"
            stem.parent.mkdir(parents=True, exist_ok=True)
            write_params_pkl(stem.with_suffix(".pkl"), params_to_file_dicts(params, shaped)[0])
            params.shape = None
            with torch.no_grad():
                vertices = shaped(params).vertices[0].numpy()
            trimesh.Trimesh(vertices, shaped.faces.numpy(), process=False).export(
                stem.with_suffix(".ply")
            )
            source = {} if t.files is None else {"source": str(t.files[f - 1])}
            frames_report.append({"split": t.split, "take": t.path.name, "frame": f, **source,
                                  **rep})  # fmt: skip
    bar.close()
    seconds = time.perf_counter() - start
    report = {
        "body_model": body, "detector": detector.name, "config": asdict(config),
        "input": str(data), "shape_from": None if shape_from is None else str(shape_from),
        "calibration": calibration, "shape": shape_report, "recalibration": recal_report,
        "frames": frames_report,
        "seconds": round(seconds, 2),
        "seconds_per_frame": round(sum(fr["seconds"] for fr in frames_report)
                                   / max(len(frames_report), 1), 3),
    }  # fmt: skip
    (out / "register_report.json").write_text(json.dumps(report, indent=1, default=_json))
    return report


def _json(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


__all__ = ["RegisterConfig", "Registrar", "register_subject", "find_takes"]
