"""The SNARF baseline (Chen et al., ICCV 2021) as the paper compares it: the neural trainer
with all-bone initialisation (no part-aware sampling or init sets), the fields conditioned on
body pose only, and no face or hand skinning supervision (body-only rig: no surface skinning
loss, no finger/jaw/eye joint targets; its skinning starts with rigid hands and face and must
learn fingers and jaw from occupancy alone).  Sizes are X-Avatar's, preset for preset.

In RGB-D mode the same configuration is the **PINA** baseline of seed Tab. 9 (an SDF from one
depth view per frame, body-only condition, all-bone inits, no part-aware sampling):
``xavatar baseline pina`` = ``xavatar baseline snarf --mode rgbd``.
"""

from dataclasses import replace

from xavatar.methods import xavatar
from xavatar.methods.base import MethodPreset, copy_config
from xavatar.methods.neural import NeuralMethod
from xavatar.train.config import NeuralConfig


def snarf_config(base: NeuralConfig) -> NeuralConfig:
    """SNARF's settings on top of an X-Avatar config of the same sizes."""
    cfg = copy_config(base)
    # no per-part residual gains: they read the body model's part labels (X-Avatar's)
    cfg.model = replace(cfg.model, condition="pose", residual_scale_hands=1.0,
                        residual_scale_face=1.0)  # fmt: skip
    # all-bone inits, never the registration's starts (those would give it X-Avatar's
    # part knowledge, and more); the quick preset's colour samples, which train only the
    # texture field (our addition: SNARF has none), keep their registration starts
    # (TrainConfig.color_registration_starts)
    # and no level loss (our addition to X-Avatar's training, TrainConfig.level_points):
    # measured on the quick demo it made SNARF worse (All CD 9.63 → 10.18 mm) and slower
    # (1.7 → 2.3 s/it), and the baseline keeps what serves it best
    # and its part grids at the full skinning rate: SNARF has to learn its finger and jaw
    # weights from the occupancy alone, through those grids (X-Avatar starts from the full
    # rig's and slows them down, TrainConfig.part_skinning_lr_scale)
    cfg.train = replace(cfg.train, part_aware=False, rig="body_only", lambda_surface=0.0,
                        registration_starts=False, level_points=0,
                        part_skinning_lr_scale=1.0)  # fmt: skip
    return cfg


METHOD = NeuralMethod(
    "snarf",
    "SNARF",
    "SNARF baseline: all-bone init, body-pose condition, body-only rig (rigid hands and face)",
    {
        name: MethodPreset(f"SNARF at X-Avatar's {name} sizes", snarf_config(p.config))
        for name, p in xavatar.METHOD.presets.items()
    },
    {
        name: MethodPreset(
            f"PINA (SNARF in RGB-D mode) at X-Avatar's {name} RGB-D sizes", snarf_config(p.config)
        )  # fmt: skip
        for name, p in xavatar.METHOD.rgbd_presets.items()
    },
    rgbd_display_name="PINA",
)
