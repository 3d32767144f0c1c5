"""The rigs a neural avatar's skinning is supervised with (full / body-only)."""

import pytest
import torch

from xavatar.train.rig import body_only_bone_map, body_only_skinning_weights, make_rig


@pytest.mark.parametrize("name", ["anny_body", "smplx_body"])
def test_body_only_skinning_folds_fingers_jaw_and_eyes(name, request):
    """The body-only rig moves finger weights onto the wrist and jaw/eye weights onto the head;
    weights of vertices that no folded bone touches are unchanged, rows still sum to 1."""
    body = request.getfixturevalue(name)
    w = body.skinning_weights
    folded = body_only_skinning_weights(body)
    head = body.bone_names.index("head")
    wrists = [int(body.bone_groups[g][0]) for g in ("left_hand", "right_hand")]
    fingers = [i for g in ("left_hand", "right_hand") for i in body.bone_groups[g].tolist()
               if i not in wrists]  # fmt: skip
    below_head = [j for j in range(body.num_bones) if body.parents[j] == head]
    assert body.parents[wrists[0]] not in body.bone_groups["left_hand"].tolist()
    assert torch.allclose(folded.sum(-1), torch.ones(len(w)), atol=1e-5)
    assert folded[:, fingers + below_head].abs().max() == 0
    moved = w[:, fingers + below_head].sum(-1) > 0
    assert moved.any()
    assert torch.equal(folded[~moved], w[~moved])
    # each wrist gains exactly its fingers' mass, the head exactly the jaw and eye mass
    for g, wrist in zip(("left_hand", "right_hand"), wrists, strict=True):
        own = [i for i in body.bone_groups[g].tolist() if i != wrist]
        assert torch.allclose(folded[:, wrist], w[:, wrist] + w[:, own].sum(-1), atol=1e-6)
    assert torch.allclose(folded[:, head], w[:, head] + w[:, below_head].sum(-1), atol=1e-6)
    # spread: 10 % of the wrist weight goes evenly to the fingers, wherever the vertex is
    spread = body_only_skinning_weights(body, 0.1)
    assert torch.allclose(spread.sum(-1), torch.ones(len(w)), atol=1e-5)
    lw, lf = wrists[0], [i for i in body.bone_groups["left_hand"].tolist() if i != wrists[0]]
    assert torch.allclose(spread[:, lw], 0.9 * folded[:, lw], atol=1e-6)
    even = (0.1 * folded[:, lw] / len(lf))[:, None].expand(-1, len(lf))
    assert torch.allclose(spread[:, lf], even, atol=1e-6)
    even = (0.1 * folded[:, head] / len(below_head))[:, None].expand(-1, len(below_head))
    assert torch.allclose(spread[:, below_head], even, atol=1e-6)
    with pytest.raises(ValueError):
        body_only_skinning_weights(body, 1.0)


def test_rigs_keep_all_or_only_unfolded_bones(anny_body):
    full, body_only = make_rig(anny_body, "full"), make_rig(anny_body, "body_only")
    assert full.kept_bones == list(range(1, anny_body.num_bones))
    folded = [j for j, t in enumerate(body_only_bone_map(anny_body)) if t != j]
    assert folded and set(body_only.kept_bones) == set(range(1, anny_body.num_bones)) - set(folded)
    assert torch.equal(full.skinning_weights, anny_body.skinning_weights)
    assert body_only.cache_tag() and not full.cache_tag()
    with pytest.raises(ValueError, match="unknown rig"):
        make_rig(anny_body, "smpl")
