"""Golden configs: every preset of every method resolves to the values checked in under
tests/methods/golden/ (a silent default change fails here).  To change a preset on purpose,
regenerate with ``python -m tests.methods.test_presets`` and review the diff."""

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from xavatar.errors import XAvatarError
from xavatar.methods import METHODS, get_method, set_fields

GOLDEN = Path(__file__).parent / "golden"
#: (method, preset name) pairs; a neural method's RGB-D presets are named "<preset>-rgbd".
PRESETS = [(m, p) for m, method in METHODS.items() for p in method.presets] + [
    (m, f"{p}-rgbd") for m, method in METHODS.items() for p in getattr(method, "rgbd_presets", {})
]


def _config(method: str, preset: str):
    if preset.endswith("-rgbd"):
        return get_method(method).config(preset.removesuffix("-rgbd"), "rgbd")
    return get_method(method).config(preset)


def _resolved(method: str, preset: str) -> dict:
    return json.loads(json.dumps(asdict(_config(method, preset))))


@pytest.mark.parametrize(("method", "preset"), PRESETS)
def test_preset_matches_its_golden_file(method, preset):
    path = GOLDEN / f"{method}-{preset}.json"
    assert path.exists(), f"no golden file for {method}/{preset}"
    golden = json.loads(path.read_text())
    assert _resolved(method, preset) == golden
    # the dict round-trips into the same config (what a run folder's config.json rebuilds)
    m = get_method(method)
    assert asdict(m.config_from_dict(golden)) == asdict(_config(method, preset))


def test_every_golden_file_is_a_preset():
    assert {p.stem for p in GOLDEN.glob("*.json")} == {f"{m}-{p}" for m, p in PRESETS}


def test_rgbd_presets_are_the_scan_ones_with_the_rgbd_objective():
    """seed §2.6: an SDF, no bone occupancy, normal weight 0.1, eikonal 0.5; the paper preset
    at Adam 1e-4 and 12,000 points of one frame, free-space carving only in quick."""
    for preset in ("quick", "paper"):
        scan, rgbd = _resolved("xavatar", preset), _resolved("xavatar", f"{preset}-rgbd")
        # the texture feature grid stays off in RGB-D mode until it is measured there; the
        # displaced and scans priors need scans: RGB-D's are the body's and the fused depth;
        # the per-part residual gains were measured in scan mode only
        prior = scan["model"]["geometry_prior"]
        prior = {"displaced": "body", "scans": "depth"}.get(prior, prior)
        assert rgbd["model"] == {**scan["model"], "geometry": "sdf", "color_grid_channels": 0,
                                 "prior_expressions": False, "geometry_prior": prior,
                                 "residual_scale_hands": 1.0,
                                 "residual_scale_face": 1.0}  # fmt: skip
        assert rgbd["train"]["lambda_tv"] == 0
        t = rgbd["train"]
        assert (t["lambda_bone"], t["lambda_normal"], t["lambda_eikonal"]) == (0, 0.1, 0.5)
    paper = _resolved("xavatar", "paper-rgbd")["train"]
    assert (paper["lr"], paper["points_per_frame"], paper["frames_per_batch"]) == (1e-4, 12000, 1)
    assert paper["free_points"] == 0 and _resolved("xavatar", "quick-rgbd")["train"]["free_points"]


def test_snarf_is_x_avatar_with_its_four_differences():
    """SNARF is a configuration of the one neural trainer, not a code path (in RGB-D mode
    too, where it is PINA)."""
    for preset in ("quick", "paper", "quick-rgbd", "paper-rgbd"):
        x, s = _resolved("xavatar", preset), _resolved("snarf", preset)
        diff = {f"{k}.{f}" for k in ("model", "train") for f in x[k] if x[k][f] != s[k][f]}
        # X-Avatar's speed design of the quick presets (starts from the registration) is off
        expected = {"model.condition", "train.part_aware", "train.rig", "train.lambda_surface"}
        if x["train"]["registration_starts"]:
            expected.add("train.registration_starts")
        if x["train"]["level_points"]:  # X-Avatar's level loss (ours) is not SNARF's
            expected.add("train.level_points")
        if x["train"]["part_skinning_lr_scale"] != 1.0:  # SNARF learns its fingers there
            expected.add("train.part_skinning_lr_scale")
        for part in ("hands", "face"):  # per-part residual gains read X-Avatar's part labels
            if x["model"][f"residual_scale_{part}"] != 1.0:
                expected.add(f"model.residual_scale_{part}")
        assert diff == expected
        assert not s["train"]["registration_starts"]
        assert s["model"]["condition"] == "pose" and s["train"]["rig"] == "body_only"


def test_presets_are_fresh_copies_and_fields_are_settable():
    a = get_method("xavatar").config("quick")
    set_fields(a, {"train.lambda_tv": 0.3, "model.broyden_steps": 5})
    b = get_method("xavatar").config("quick")
    assert a.train.lambda_tv == 0.3 and b.train.lambda_tv == 0.1 and b.model.broyden_steps == 30
    with pytest.raises(XAvatarError, match="unknown setting 'train.nope'"):
        set_fields(a, {"train.nope": 1})
    assert set_fields(a, {"train.nope": 1, "train.lr": 0.1}, strict=False) == ["train.lr"]


def test_key_value_overrides_parse_as_json_or_stay_strings():
    from xavatar.methods import parse_field

    assert parse_field("train.lr=2.5e-4") == ("train.lr", 2.5e-4)
    assert parse_field("train.registration_starts=false") == ("train.registration_starts", False)
    assert parse_field("model.voxel_part_res=[32,32,32]") == ("model.voxel_part_res", [32, 32, 32])
    assert parse_field("train.prior_carry=search") == ("train.prior_carry", "search")
    assert parse_field("a.b=x=y") == ("a.b", "x=y")  # only the first "=" splits
    for bad in ("train.lr", "=1"):
        with pytest.raises(XAvatarError, match="expected KEY=VALUE"):
            parse_field(bad)


if __name__ == "__main__":  # regenerate the golden files
    GOLDEN.mkdir(exist_ok=True)
    for m, p in PRESETS:
        (GOLDEN / f"{m}-{p}.json").write_text(json.dumps(_resolved(m, p), indent=1) + "\n")
