"""The staged fitter: landmark regressor, robust kernel, Kabsch, stages lowering their energy and
recovering a known pose, the penetration term."""

import numpy as np
import torch
import trimesh

from tests.conftest import random_params
from xavatar.fitting.fit import (
    Fitter,
    ScanTarget,
    Stage,
    clothing_thickness,
    gmof,
    kabsch,
    thickness_bins,
)
from xavatar.fitting.landmarks import fit_regressor
from xavatar.fitting.poser import Poser


def _landmarks(body, count=60, seed=0):
    """A regressor over every 3rd joint and random canonical vertices."""
    rng = np.random.default_rng(seed)
    cano = body.canonical()
    v, j = cano.vertices[0].numpy(), cano.joints[0].numpy()
    pts = np.concatenate([j[::3], v[rng.choice(len(v), count, replace=False)]])
    names = [f"p{i}" for i in range(len(pts))]
    return fit_regressor(names, pts, v, j), v, j


def test_regressor_reproduces_its_points_convexly(anny_body):
    reg, v, j = _landmarks(anny_body)
    w = reg.weight.numpy()
    assert (w >= 0).all() and np.allclose(w.sum(1), 1, atol=1e-6)
    assert reg.residual.max() < 1e-4  # joints and vertices are in their own candidate pools
    out = reg(torch.from_numpy(v)[None].float(), torch.from_numpy(j)[None].float())[0].numpy()
    assert np.abs(out[:3] - j[::3][:3]).max() < 1e-4
    # an interior point between two vertices gets their midpoint combination
    mid = (v[0] + v[1]) / 2
    r2 = fit_regressor(["m"], mid[None], v, j)
    assert r2.residual[0] < 1e-3


def test_gmof_and_kabsch_by_hand():
    r2 = torch.tensor([0.0, 1.0, 4.0, 1e6])
    assert torch.allclose(gmof(r2, 2.0), torch.tensor([0.0, 4 / 5, 16 / 8, 4 * 1e6 / (4 + 1e6)]))
    rng = np.random.default_rng(1)
    a = rng.normal(size=(10, 3))
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    r, t = kabsch(a, a @ rot.T + [1.0, 2.0, 3.0])
    assert np.allclose(r, rot, atol=1e-9) and np.allclose(t, [1, 2, 3], atol=1e-9)


def test_stages_lower_their_energy_and_recover_a_known_pose(anny_body):
    body = anny_body
    params = random_params(body, batch_size=1, scale=0.15, expression=False)
    params.global_orient[:] = torch.tensor([0.0, 0.8, 0.0])
    params.transl[:] = torch.tensor([0.3, 0.9, -0.2])
    reg, _, _ = _landmarks(body)
    with torch.no_grad():
        truth = body(params)
        targets = reg(truth.vertices, truth.joints)
    conf = torch.ones(targets.shape[:2])
    poser = Poser(body)
    groups = {"all": np.arange(targets.shape[1])}
    fitter = Fitter(body, poser, reg, groups)
    scan = ScanTarget.from_mesh(truth.vertices[0].numpy(), body.faces.numpy(), 3000)
    state = fitter.align(fitter.initial_state(1), targets, conf, np.arange(targets.shape[1]))
    every = ("global", "transl", "body", "left_hand", "right_hand", "jaw")
    stages = [
        Stage("global", ("global", "transl"), 3, landmarks={"all": 1.0}, sigma_cm=30),
        Stage("pose", every, 8, landmarks={"all": 1.0}, sigma_cm=30, pose_prior=1e-4),
        Stage("surface", every, 4, landmarks={"all": 1.0}, scan_to_body=1.0, body_to_scan=1.0,
              sigma_cm=3, pose_prior=1e-4),
    ]  # fmt: skip
    state, log = fitter.run(state, stages, targets, conf, [scan])
    for entry in log:
        assert entry["energy_end"] < entry["energy_start"], entry
    with torch.no_grad():
        v, j = fitter.pose(state)
        lm_err = (reg(v, j) - targets).norm(dim=-1).mean().item()
        v_err = (v - truth.vertices).norm(dim=-1).mean().item()
    assert lm_err < 0.005 and v_err < 0.01, (lm_err, v_err)


def test_penetration_term_sees_a_hand_inside_the_torso(anny_body):
    body = anny_body
    poser = Poser(body)
    reg, _, _ = _landmarks(body, count=5)
    fitter = Fitter(body, poser, reg, {"all": np.arange(5)})
    state = fitter.initial_state(1)
    with torch.no_grad():
        rest = fitter.penetration_energy(*fitter.pose(state))
        # swing the left upper arm down and across: the forearm passes through the torso
        arm = body.bone_names.index("upperarm01.L")
        state.rotations[0, arm] = torch.tensor([0.0, 0.0, -2.2])
        folded = fitter.penetration_energy(*fitter.pose(state))
    assert rest < 1e-3 and folded > 0.1, (float(rest), float(folded))


def test_joint_landmarks_rotating_mask_and_temporal_terms(anny_body):
    """Joints as landmarks; bones outside ``rotating`` keep their start; the temporal terms
    make a noisy sequence fit smoother and closer to the truth."""
    from xavatar.fitting.landmarks import LandmarkRegressor

    body = anny_body
    poser = Poser(body, expressions=False)
    assert poser.expression_basis.shape[0] == 0
    names = ["root", "upperleg01.L", "lowerleg01.L", "foot.L", "upperleg01.R", "lowerleg01.R",
             "foot.R", "spine01", "neck01", "head", "upperarm01.L", "lowerarm01.L", "wrist.L",
             "upperarm01.R", "lowerarm01.R", "wrist.R"]  # fmt: skip
    joints = [body.bone_names.index(n) for n in names]
    reg = LandmarkRegressor.of_joints(names, joints, poser.num_vertices)
    t = 16
    rotations = torch.zeros(t, body.num_bones, 3)
    phase = torch.linspace(0, 3.0, t)[:, None]
    for n in names[1:-1]:  # smooth swings of the bones whose child is a landmark
        rotations[:, body.bone_names.index(n)] = 0.3 * torch.sin(phase + len(n)) * torch.ones(3)
    transl = torch.zeros(t, 3)
    transl[:, 2] = torch.linspace(0, 0.5, t)
    with torch.no_grad():
        truth = poser(rotations, transl)[1][:, joints]
    # the regressor reads the joints: landmarks of the true pose are the true joints
    with torch.no_grad():
        v, j = poser(rotations[:2], transl[:2])
    assert torch.allclose(reg(v, j), truth[:2])
    noisy = truth + 0.01 * torch.randn(truth.shape, generator=torch.Generator().manual_seed(0))
    rotating = torch.zeros(body.num_bones, dtype=torch.bool)
    rotating[[0] + joints[1:-1]] = True
    fitter = Fitter(body, poser, reg, {"all": np.arange(len(names))}, rotating=rotating)
    start = fitter.initial_state(t)
    start.transl = transl.clone()
    start.rotations[:, body.bone_names.index("jaw")] = 0.2  # not rotating: must stay
    conf = torch.ones(noisy.shape[:2])
    results, state = {}, start
    for label, smooth in (("plain", {}), ("temporal", {"temporal": 0.35, "temporal_rotation": 0.3,
                                                       "temporal_order": 3})):  # fmt: skip
        # the temporal stage refines the plain fit (stages run one after another)
        stage = Stage(label, ("global", "transl", "body"), 8, landmarks={"all": 1.0},
                      sigma_cm=20.0, pose_prior=1e-4, **smooth)  # fmt: skip
        state, log = fitter.run(state, [stage], noisy, conf)
        assert log[0]["energy_end"] < log[0]["energy_start"]
        assert torch.equal(state.rotations[:, ~rotating], start.rotations[:, ~rotating])
        with torch.no_grad():
            fitted = poser(state.rotations, state.transl)[1][:, joints]
        jerk = (fitted[3:] - 3 * fitted[2:-1] + 3 * fitted[1:-2] - fitted[:-3]).norm(dim=-1)
        results[label] = (float((fitted - truth).norm(dim=-1).mean()), float(jerk.mean()))
    (e_plain, j_plain), (e_smooth, j_smooth) = results["plain"], results["temporal"]
    # measured: error 11.6 → 6.5 mm, jerk 46.8 → 3.2 mm/frame³
    assert e_smooth < 0.8 * e_plain and j_smooth < 0.3 * j_plain, results


def test_clothing_side_residuals_use_the_small_scale(anny_body):
    """A scan 3 cm outside the body (clothing) pulls with the clothing scale; a scan 3 cm
    inside it (body sticking out) mostly with the full scale, whatever the clothing scale."""
    body = anny_body
    reg, v, _ = _landmarks(body)
    fitter = Fitter(body, Poser(body), reg, {"all": np.arange(3)})
    verts = torch.from_numpy(v).float()[None]
    mesh = trimesh.Trimesh(v, body.faces.numpy(), process=False)
    normals = torch.from_numpy(np.asarray(mesh.vertex_normals)).float()
    energies = {}
    for side, sign in (("out", 1.0), ("in", -1.0)):
        shifted = (verts[0] + sign * 0.03 * normals).numpy()
        scan = ScanTarget.from_mesh(shifted, body.faces.numpy(), 3000)
        for cs in (None, 1.0):
            stage = Stage("s", ("body",), 1, scan_to_body=1.0, body_to_scan=1.0, sigma_cm=3,
                          clothing_sigma_cm=cs)  # fmt: skip
            fitter._refresh = True
            energies[side, cs] = float(fitter.surface_energy(verts, [scan], stage, 3.0))
    # by hand: 3 cm residuals, ρ = σ² r² / (σ² + r²) = 4.5 at σ 3, 0.9 at σ 1 (per part mean)
    assert energies["out", 1.0] < 0.3 * energies["out", None]
    # inwards most residuals keep the full scale (pairs in folds such as the armpits and
    # between the fingers can land on the other side)
    assert energies["in", 1.0] > 0.75 * energies["in", None], energies
    assert energies["out", None] > 0 and energies["in", None] > 0


def test_clothing_thickness_by_hand():
    # ring 0: four vertices (two of them loose); ring 1: three; two face/hand vertices
    bins = np.array([0, 0, 0, 0, 1, 1, 1, -1, -1])
    depths = np.array([
        [1.0, 2.0, 3.0, 2.5, 1.0, 1.0, 1.0, 0.2, 2.0],
        [1.2, 2.2, 2.8, 9.0, 1.0, 1.0, 1.0, 0.4, 2.0],
        [0.8, 1.8, 3.2, 9.0, np.nan, 1.0, 1.0, 0.0, 2.0],
    ])  # fmt: skip
    t = clothing_thickness(depths, bins, loose_cm=3.0, skin_cm=1.0, min_count=2)
    # per-vertex medians over frames: 1.0, 2.0, 3.0 (not < 3: loose), 9.0 (loose), 1.0 ...
    assert np.isnan(t[2]) and np.isnan(t[3])  # loose: fitted one-sided
    assert t[0] == t[1] == 1.5  # the ring's median of its tight vertices (1.0, 2.0)
    assert (t[4:7] == 1.0).all()
    assert t[7] == 0.0 and np.isnan(t[8])  # bare face/hand vertex; one 2 cm out is not skin
    t = clothing_thickness(depths, bins, min_count=4)
    assert np.isnan(t[:7]).all()  # rings with too few tight vertices stay unknown
    assert clothing_thickness(-np.ones((1, 4)), np.zeros(4, int), min_count=1).max() == 0.0


def test_known_thickness_centres_the_body_in_its_clothing(anny_body):
    """A body 8 mm forward inside a uniform 1.5 cm garment (perpendicular to every limb of
    the star pose): the one-sided clothing term pushes it further out of centre (it is still
    inside the cloth, and the near side pulls), the thickness term pulls it back, with the
    thickness known and with the one read from the off-centre fit itself (thin in front,
    thick behind: the rings' medians are the garment's)."""
    body = anny_body
    reg, v, _ = _landmarks(body)
    fitter = Fitter(body, Poser(body), reg, {"all": np.arange(3)})
    faces = body.faces.numpy()
    normals = np.asarray(trimesh.Trimesh(v, faces, process=False).vertex_normals)
    scan = ScanTarget.from_mesh(v + 0.015 * normals, faces, 4000)
    stage = Stage("s", ("body",), 1, scan_to_body=1.0, body_to_scan=1.0, sigma_cm=3,
                  clothing_sigma_cm=0.5)  # fmt: skip
    names, bone = body.bone_names, body.skinning_weights.numpy().argmax(1)
    # torso and limbs (toes, head and neck are too bumpy for a 1.5 cm offset surface)
    limbs = (body.part_labels.numpy() == 0) & np.array(
        [not names[b].startswith(("head", "toe", "foot", "neck", "jaw", "eye")) for b in bone]
    )
    off = torch.from_numpy(v).float() + torch.tensor([0.0, 0.0, 0.008])
    depth = fitter.clothing_depth(off, scan)
    t = clothing_thickness(depth[None], thickness_bins(body))
    known = limbs & np.isfinite(t)
    assert known.sum() > 0.9 * limbs.sum()
    assert np.nanstd(depth[limbs]) > 0.5  # the raw depths: 0.7 cm in front … 2.3 behind
    assert abs(np.median(t[known]) - 1.5) < 0.15  # measured 1.45

    def pull(thickness) -> float:
        """dE/dz at the off-centre body (> 0: back towards the centre)."""
        given = None if thickness is None else torch.from_numpy(thickness).float()
        fitter.clothing_thickness = given
        fitter._refresh = True
        shift = torch.zeros(3, requires_grad=True)
        fitter.surface_energy((off + shift)[None], [scan], stage, 3.0).backward()
        return float(shift.grad[2])

    one_sided = pull(None)
    read = pull(np.where(limbs, t, np.nan))
    known_t = pull(np.where(limbs, 1.5, np.nan))
    # measured: −45.8, +16.3, +50.9
    assert one_sided < 0 < read < known_t, (one_sided, read, known_t)


def test_face_stage_recovers_a_known_expression(anny_body):
    """The face at the true pose with a 0.4 smile, scanned: the face stage (expression free,
    face-region Chamfer) recovers the smile.  Without the expression's metre scaling L-BFGS
    left it at 0.001 (issue 13); measured 1.1 → 0.01 mm face vertex error, smile 0.38."""
    body = anny_body
    params = random_params(body, batch_size=1, scale=0.1, expression=False)
    smile = [body.expression_labels.index(n) for n in ("mouthSmileLeft", "mouthSmileRight")]
    params.expression = torch.zeros(1, body.n_expression)
    params.expression[0, smile] = 0.4
    reg, _, _ = _landmarks(body)
    poser = Poser(body)
    fitter = Fitter(body, poser, reg, {"all": np.arange(3)})
    with torch.no_grad():
        truth = body(params)
    scan = ScanTarget.from_mesh(truth.vertices[0].numpy(), body.faces.numpy(), 3000)
    state = fitter.initial_state(1)
    state.rotations = poser.rotations_of(params).detach().clone()
    state.transl = params.transl.detach().clone()
    face = fitter.face_vertices
    with torch.no_grad():
        before = (fitter.pose(state)[0][0, face] - truth.vertices[0, face]).norm(dim=-1).mean()
    stage = Stage("face", ("expression",), 10, scan_to_body=2.0, body_to_scan=1.0,
                  face_surface=2.0, sigma_cm=2, expression_prior=1e-3)  # fmt: skip
    targets = torch.zeros(1, reg.weight.shape[0], 3)
    state, log = fitter.run(state, [stage], targets, torch.zeros(1, reg.weight.shape[0]), [scan])
    assert log[0]["energy_end"] < log[0]["energy_start"]
    with torch.no_grad():
        after = (fitter.pose(state)[0][0, face] - truth.vertices[0, face]).norm(dim=-1).mean()
    fitted = state.expression[0, smile]
    assert float(before) > 5e-4 and float(after) < 0.1 * float(before), (before, after)
    assert torch.allclose(fitted, torch.tensor([0.4, 0.4]), atol=0.05), fitted
    low, high = body.expression_fit_range  # the values a face takes (inside the accepted)
    assert low <= float(state.expression.min()) and float(state.expression.max()) <= high
