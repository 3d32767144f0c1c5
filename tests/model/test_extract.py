"""Posed meshes of an avatar: colours through the mesh's normals vs the field's (reference)."""

import numpy as np
import torch

from xavatar.model.avatar import XAvatar
from xavatar.model.extract import posed_mesh, vertex_normals


def test_vertex_normals_of_a_cube_point_outward():
    import trimesh

    box = trimesh.creation.box()
    n = vertex_normals(np.asarray(box.vertices), np.asarray(box.faces))
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
    assert (np.sum(n * box.vertices, axis=1) > 0).all()  # corners: along the diagonal, outward


def test_mesh_normals_give_the_reference_colours(anny_body):
    """The texture field fed the posed mesh's vertex normals matches the field-normal reference
    (same surface), and both meshes are identical."""
    from xavatar.methods import get_method

    torch.manual_seed(0)
    cfg = get_method("xavatar").config("quick").model
    avatar = XAvatar(cfg, anny_body).eval()
    p = anny_body.zero_params(1)
    p.body_pose[:, :6] = 0.3
    with torch.no_grad():
        posed = anny_body(p)
        cond = anny_body.condition(p)
    args = (avatar, cond, posed.bone_transforms, 48, "fast")
    v_mesh, f_mesh, c_mesh = posed_mesh(*args, normals="mesh")
    v_field, f_field, c_field = posed_mesh(*args, normals="field")
    assert np.array_equal(v_mesh, v_field) and np.array_equal(f_mesh, f_field)
    diff = np.abs(c_mesh.astype(float) - c_field.astype(float)).mean(1)
    assert diff.mean() < 3.0 and np.percentile(diff, 90) < 8.0, (diff.mean(), diff.max())
    # the normals themselves: the skinned mesh's vertex normals vs −J⁻ᵀ∇f at its vertices
    from xavatar.model.extract import canonical_surface

    v, f = canonical_surface(avatar, cond, 48)
    xc = torch.from_numpy(v)[None]
    with torch.no_grad():
        xd = avatar.deformer.forward_skinning(xc, posed.bone_transforms)[0].numpy()
    field_n, _ = avatar.normals_and_color(xc, cond, posed.bone_transforms, color=False)
    cos = np.sum(vertex_normals(xd, f) * field_n[0].detach().numpy(), axis=1)
    assert np.median(cos) > 0.97 and np.percentile(cos, 10) > 0.8, np.percentile(cos, [10, 50])


def _surface_distance_mm(a_vertices, a_faces, b_vertices, b_faces):
    """Symmetric mean vertex-to-surface distance (mm) between two meshes."""
    import trimesh

    ma = trimesh.Trimesh(a_vertices, a_faces, process=False)
    mb = trimesh.Trimesh(b_vertices, b_faces, process=False)
    d1 = trimesh.proximity.closest_point(mb, ma.vertices)[1]
    d2 = trimesh.proximity.closest_point(ma, mb.vertices)[1]
    return 500 * (d1.mean() + d2.mean())


def test_tracked_surface_matches_per_frame_extraction(anny_body):
    """Track mode (extract once, then secant steps per frame) against per-frame marching cubes
    (fast mode, the reference) over frames whose condition changes."""
    from xavatar.methods import get_method
    from xavatar.model.extract import SurfaceTracker

    torch.manual_seed(0)
    avatar = XAvatar(get_method("xavatar").config("quick").model, anny_body).eval()
    with torch.no_grad():  # a residual that depends on the condition: the surface moves
        for prm in avatar.shape_net.parameters():
            prm.mul_(1.5)
    p = anny_body.zero_params(3)
    p.body_pose[1, :6] = 0.3
    p.body_pose[2, :6] = 0.6
    p.expression[2] = 0.8
    with torch.no_grad():
        posed, cond = anny_body(p), anny_body.condition(p)
    tracker = SurfaceTracker(avatar, 64)
    moved = []
    for i in range(3):
        args = (avatar, cond[i : i + 1], posed.bone_transforms[i : i + 1], 64)
        v_ref, f_ref, _ = posed_mesh(*args, "fast")
        v_trk, f_trk, _ = posed_mesh(*args, "track", tracker=tracker)
        assert _surface_distance_mm(v_ref, f_ref, v_trk, f_trk) < 1.0
        moved.append(tracker.vertices.clone())
    assert tracker.extractions == 1  # tracked, not re-extracted
    # the texture features the tracker hands on are the geometry network's at its vertices
    with torch.no_grad():
        _, embedded, feature = avatar.occupancy_and_features(tracker.vertices, cond[2:3])
    assert torch.allclose(tracker.features[1], feature, atol=1e-5)
    assert torch.allclose(tracker.features[0], embedded)
    # the same condition again: the surface is already there, no vertex steps
    posed_mesh(avatar, cond[2:3], posed.bone_transforms[2:3], 64, "track", tracker=tracker)
    assert tracker.extractions == 1 and tracker.stepped < 0.01 * tracker.vertices.shape[1]
    assert (moved[2] - moved[0]).norm(dim=-1).max() > 1e-3  # the surface did move
    # a tracker that may not fail anywhere re-extracts instead
    strict = SurfaceTracker(avatar, 64, tolerance=0.0, max_failures=0.0)
    for i in range(2):
        posed_mesh(avatar, cond[i : i + 1], posed.bone_transforms[i : i + 1], 64, "track",
                   tracker=strict)  # fmt: skip
    assert strict.extractions == 2


def test_tracked_vertices_stay_on_the_surface_over_a_sequence(anny_body):
    """Eight frames of a slowly changing condition: no tracked vertex wanders off — the
    farthest one stays within a grid cell of the per-frame extraction on every frame, also
    where the normals point the wrong way (those vertices take gradient steps instead of
    drifting along them)."""
    import trimesh

    from xavatar.methods import get_method
    from xavatar.model.extract import SurfaceTracker, canonical_surface

    torch.manual_seed(0)
    avatar = XAvatar(get_method("xavatar").config("quick").model, anny_body).eval()
    with torch.no_grad():
        for prm in avatar.shape_net.parameters():
            prm.mul_(1.5)
    frames = 8
    p = anny_body.zero_params(frames)
    ramp = torch.linspace(0, 1, frames)
    p.body_pose[:, :6] = 0.6 * ramp[:, None]
    p.expression[:, :4] = 0.8 * ramp[:, None]
    with torch.no_grad():
        cond = anny_body.condition(p)
    tracker = SurfaceTracker(avatar, 64)
    cell = float((avatar.bbox_max - avatar.bbox_min).max()) / 63
    worst = []
    for i in range(frames):
        if i == 2:  # a patch whose normals point inwards (its faces' winding flipped): along
            # them the logit rises; those vertices must take gradient steps, not drift
            x = tracker.vertices[0, :, 0].numpy()
            patch = (x[tracker.faces] > np.percentile(x, 95)).all(1)
            tracker.faces = tracker.faces.copy()
            tracker.faces[patch] = tracker.faces[patch][:, ::-1]
        xc, _ = tracker.surface(cond[i : i + 1])
        v_ref, f_ref = canonical_surface(avatar, cond[i : i + 1], 64)
        d = trimesh.proximity.closest_point(trimesh.Trimesh(v_ref, f_ref, process=False),
                                            xc[0].numpy())[1]  # fmt: skip
        worst.append(d.max())
    assert tracker.extractions == 1
    assert max(worst) < cell, (worst, cell)
