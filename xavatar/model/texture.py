"""A learned feature grid for the texture field (our addition for the CPU presets).

X-Avatar's texture field is an 8 × 256 MLP of the canonical point, the deformed normal and the
geometry network's features; at the sizes a CPU trains in minutes (3 × 64, a few hundred
steps) such an MLP only learns a smooth average — no stripes, no logo.  A trilinear feature
grid in canonical space (Instant-NGP / Plenoxels spirit) gives it the spatial detail: its
features at x_c are one more input of the same MLP, so the MLP still decides the colour from
normal and pose.  Zero-initialised: a fresh grid leaves the texture field as it was.
"""

import math

import torch
from torch import Tensor, nn

from xavatar.model.skinning import VoxelGrids

#: Features are stored ÷ this factor: Adam moves each parameter by about the learning rate per
#: step, so the features move this many times faster than the MLP's weights (a per-parameter
#: learning-rate multiplier that needs no separate optimiser group).
FEATURE_SCALE = 10.0


class FeatureGrid(nn.Module):
    """Features (…, C) at canonical points (…, 3): trilinear over voxel grids (box 0 covers
    everything; later boxes, e.g. a finer head grid, override it where they contain x).

    boxes: list of (min (3,), max (3,), resolution (D, H, W)) as :class:`VoxelGrids`.
    """

    def __init__(self, boxes, channels: int) -> None:
        super().__init__()
        if channels < 1:
            raise ValueError(f"a feature grid needs ≥ 1 channel, got {channels}")
        self.channels = channels
        self.grids = VoxelGrids(boxes)
        self.values = nn.ParameterList(
            [nn.Parameter(torch.zeros(math.prod(res), channels)) for res in self.grids.res]
        )

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape[:-1]
        out = self.grids.interpolate(list(self.values), x.reshape(-1, 3))
        return (FEATURE_SCALE * out).reshape(*shape, self.channels)
