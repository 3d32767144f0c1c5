"""Export a body model for inspection: canonical mesh with part colours, labels, bone data."""

import json
from pathlib import Path

import numpy as np
import trimesh

from xavatar.body.base import BodyModel
from xavatar.body.parts import PART_NAMES, PartLabel
from xavatar.io import prepare_output_dir

#: RGB per part label, used for the PLY vertex colours.
PART_COLORS: dict[PartLabel, tuple[int, int, int]] = {
    PartLabel.BODY: (180, 180, 180),
    PartLabel.FACE: (240, 160, 60),
    PartLabel.LEFT_HAND: (60, 200, 80),
    PartLabel.RIGHT_HAND: (60, 110, 230),
    PartLabel.EYES_MOUTH: (220, 40, 40),
}

EXPORT_FILES = ("canonical.ply", "part_labels.npy", "skinning_weights.npy", "body.json")


def body_description(body: BodyModel) -> dict:
    """Everything about a body model's structure as plain JSON-able data."""
    labels = body.part_labels.cpu()
    return {
        "format": "xavatar-body/1",
        "model": body.name,
        "frame": "xavatar world: metres, +Y up, +Z forward (subject faces +Z), +X subject's left",
        "num_vertices": body.num_vertices,
        "num_faces": int(body.faces.shape[0]),
        "bone_names": body.bone_names,
        "parents": body.parents,
        "bone_groups": {
            g: {"indices": idx.tolist(), "names": [body.bone_names[i] for i in idx.tolist()]}
            for g, idx in body.bone_groups.items()
        },
        "part_labels": {
            PART_NAMES[lab]: {
                "value": int(lab),
                "num_vertices": int((labels == lab).sum()),
                "color": list(PART_COLORS[lab]),
            }
            for lab in PartLabel
        },
        "param_shapes": {k: list(v) for k, v in body.param_shapes.items()},
        "condition_dim": body.condition_dim,
        "subject_shape": body.subject_shape[0].tolist(),
        "canonical_joints": body.canonical_joints.cpu().numpy().round(6).tolist(),
    }


def export_body_model(body: BodyModel, out_dir: str | Path, force: bool = False) -> Path:
    """Write ``canonical.ply`` (part labels as vertex colours), ``part_labels.npy`` (V,),
    ``skinning_weights.npy`` (V, J) and ``body.json`` into ``out_dir``."""
    out = prepare_output_dir(out_dir, EXPORT_FILES, force=force)
    labels = body.part_labels.cpu().numpy()
    palette = np.array([PART_COLORS[PartLabel(i)] for i in range(len(PartLabel))], dtype=np.uint8)
    colors = np.concatenate([palette[labels], np.full((len(labels), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(
        body.canonical_vertices.detach().cpu().numpy(),
        body.faces.cpu().numpy(),
        vertex_colors=colors,
        process=False,
    )
    mesh.export(out / "canonical.ply")
    np.save(out / "part_labels.npy", labels.astype(np.int64))
    np.save(out / "skinning_weights.npy", body.skinning_weights.cpu().numpy().astype(np.float32))
    (out / "body.json").write_text(json.dumps(body_description(body), indent=1, allow_nan=False))
    return out
