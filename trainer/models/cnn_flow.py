"""CNN-Flow (paper Sec. III-B): a stacked-frame encoder whose bottleneck is the OFF, and a FlowNetS decoder.

Encoder: the paper's c7s2-64, c5s2-128, c5s2-256, c3s1-256, c3s2-512,
c3s1-512, c3s2-512, c3s2-1024, c3s1-1024 (Conv-InstanceNorm-ReLU), total
stride 64, so a 640x192 input gives an OFF of 1024 x 3 x 10.

Decoder ("upconvolutional refinement", FlowNetS): predict flow from the
OFF, then at each finer level up-convolve the features, concatenate the
encoder skip of that stride and the 2x-upsampled coarser flow, and predict
again. Four refinement levels (the default) end at stride 4, as FlowNetS.

Flow units: a flow map of stride ``s`` is in pixels of its own grid, i.e.
input-resolution pixels divided by ``s``; going one level finer multiplies
it by 2. :func:`resize_flow` turns any prediction into a flow at another
resolution (e.g. the label resolution), scaling the vectors with the grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# (kernel, stride, out_channels) per Conv-InstanceNorm-ReLU layer (paper Sec. III-B)
PAPER_ENCODER = (
    (7, 2, 64),
    (5, 2, 128),
    (5, 2, 256),
    (3, 1, 256),
    (3, 2, 512),
    (3, 1, 512),
    (3, 2, 512),
    (3, 2, 1024),
    (3, 1, 1024),
)
# up-convolution output channels, coarse to fine: strides 32, 16, 8, 4 (FlowNetS deconv5..deconv2)
PAPER_DECODER = (512, 256, 128, 64)


def resize_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a flow map, vectors scaled with the grid.

    flow: [B x 2 x h x w] (u, v) px of its grid; size: (H, W) -> [B x 2 x H x W] px of the new grid.
    """
    h, w = flow.shape[-2:]
    scale = flow.new_tensor([size[1] / w, size[0] / h])[:, None, None]
    return F.interpolate(flow, size=size, mode="bilinear", align_corners=False) * scale


class ConvBlock(nn.Sequential):
    """ckSs-C: k x k convolution (stride s, 'same' padding), InstanceNorm, ReLU.

    No convolution bias: the instance norm subtracts the per-channel mean, which cancels it.
    norm=False: convolution with bias and ReLU, no InstanceNorm (keeps per-sample magnitudes).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int, norm: bool = True) -> None:
        conv = nn.Conv2d(in_channels, out_channels, kernel, stride, padding=kernel // 2, bias=not norm)
        if norm:
            super().__init__(conv, nn.InstanceNorm2d(out_channels, affine=True), nn.ReLU(inplace=True))
        else:
            super().__init__(conv, nn.ReLU(inplace=True))


class FlowEncoder(nn.Module):
    """The Conv-InstanceNorm-ReLU stack; keeps the last feature map of every stride as a skip.

    off_norm=False: the blocks of the coarsest stride (those that make the OFF) have no InstanceNorm,
    which would remove each sample's per-channel mean and scale of the OFF, where a uniform flow lives.
    """

    def __init__(self, in_channels: int, layers: tuple[tuple[int, int, int], ...], off_norm: bool = True) -> None:
        super().__init__()
        strides = [stride for _, stride, _ in layers]
        last_level = max(i for i, s in enumerate(strides) if s != 1)  # the first block of the OFF's stride
        blocks, c = [], in_channels
        for i, (kernel, stride, out) in enumerate(layers):
            blocks.append(ConvBlock(c, out, kernel, stride, norm=off_norm or i < last_level))
            c = out
        self.blocks = nn.ModuleList(blocks)
        # a block is a skip when the next one changes the stride (or it is the last)
        self.is_skip = [i == len(strides) - 1 or strides[i + 1] != 1 for i in range(len(strides))]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x: [B x C_in x H x W] -> skips, fine to coarse: [B x C_i x H/s_i x W/s_i]; the last is the OFF."""
        skips = []
        for block, keep in zip(self.blocks, self.is_skip, strict=True):
            x = block(x)
            if keep:
                skips.append(x)
        return skips


class RefineLevel(nn.Module):
    """One FlowNetS refinement level: up-convolve, concatenate skip and upsampled flow, predict flow."""

    def __init__(self, in_channels: int, out_channels: int, skip_channels: int) -> None:
        super().__init__()
        self.upconv = nn.Sequential(
            nn.ConvTranspose2d(in_channels, out_channels, 4, 2, padding=1), nn.LeakyReLU(0.1, inplace=True)
        )
        self.out_channels = skip_channels + out_channels + 2
        self.predict = nn.Conv2d(self.out_channels, 2, 3, padding=1)

    def forward(self, x: torch.Tensor, flow: torch.Tensor, skip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: [B x C x h x w], flow: [B x 2 x h x w], skip: [B x C_s x 2h x 2w]
        -> (features [B x (C_s + C_out + 2) x 2h x 2w], flow [B x 2 x 2h x 2w] px of the finer grid)."""
        up = resize_flow(flow, skip.shape[-2:])
        x = torch.cat([skip, self.upconv(x), up], 1)
        return x, self.predict(x)


class FlowDecoder(nn.Module):
    """Flow from the OFF, refined level by level with the encoder skips (coarse to fine)."""

    def __init__(self, skip_channels: list[int], channels: tuple[int, ...]) -> None:
        """skip_channels: encoder skips fine to coarse (the last is the OFF); channels: up-conv widths."""
        super().__init__()
        if len(channels) >= len(skip_channels):
            raise ValueError(f"{len(channels)} decoder levels need more than {len(skip_channels)} encoder strides")
        self.predict = nn.Conv2d(skip_channels[-1], 2, 3, padding=1)
        levels, c = [], skip_channels[-1]
        for out, skip in zip(channels, skip_channels[-2::-1], strict=False):
            levels.append(RefineLevel(c, out, skip))
            c = levels[-1].out_channels
        self.levels = nn.ModuleList(levels)

    def forward(self, skips: list[torch.Tensor]) -> list[torch.Tensor]:
        """skips: fine to coarse, as FlowEncoder returns -> flows coarse to fine [B x 2 x h_i x w_i]."""
        x = skips[-1]
        flows = [self.predict(x)]
        for level, skip in zip(self.levels, skips[-2::-1], strict=False):
            x, flow = level(x, flows[-1], skip)
            flows.append(flow)
        return flows


class CNNFlow(nn.Module):
    """Two stacked frames -> multi-scale 2D flow and the OFF (optical flow feature)."""

    def __init__(
        self, in_channels: int, encoder: tuple = PAPER_ENCODER, decoder: tuple = PAPER_DECODER, off_norm: bool = True
    ) -> None:
        super().__init__()
        self.encoder = FlowEncoder(in_channels, encoder, off_norm)
        skip_channels = [c for (_, _, c), keep in zip(encoder, self.encoder.is_skip, strict=True) if keep]
        self.decoder = FlowDecoder(skip_channels, decoder)

    def forward(self, frames: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """frames: [B x 2C x H x W] (previous, current stacked on channels)
        -> flows: coarse to fine [B x 2 x H/s x W/s] (s = 64, 32, 16, 8, 4 by default; px of each grid),
           off: [B x C_off x H/64 x W/64] (1024 x 3 x 10 at 640x192)."""
        skips = self.encoder(frames)
        return self.decoder(skips), skips[-1]
