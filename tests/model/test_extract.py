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
    from xavatar.model.meshing import extract_mesh, largest_component

    def canonical(x):
        return avatar.canonical_occupancy(x[None], cond)[0]

    with torch.no_grad():
        v, f, _ = extract_mesh(canonical, avatar.bbox_min.numpy(), avatar.bbox_max.numpy(), 48)
    v, f = largest_component(v, f)
    xc = torch.from_numpy(v)[None]
    with torch.no_grad():
        xd = avatar.deformer.forward_skinning(xc, posed.bone_transforms)[0].numpy()
    field_n, _ = avatar.normals_and_color(xc, cond, posed.bone_transforms, color=False)
    cos = np.sum(vertex_normals(xd, f) * field_n[0].detach().numpy(), axis=1)
    assert np.median(cos) > 0.97 and np.percentile(cos, 10) > 0.8, np.percentile(cos, [10, 50])
