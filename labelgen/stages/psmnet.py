"""PSMNet (Chang & Chen, "Pyramid Stereo Matching Network", CVPR 2018), stacked-hourglass variant.

Inference only. Module and parameter names follow the authors' release so that
their checkpoints (``torch.save({'state_dict': ...})`` of an ``nn.DataParallel``
model, keys prefixed ``module.``) load strictly:

  feature_extraction  CNN + spatial pyramid pooling (paper Table 1, conv0_1 .. fusion)
  dres0, dres1        two 3D conv pairs on the concatenation cost volume (3Dconv0, 3Dconv1)
  dres2 .. dres4      three stacked hourglasses with residual links between them
  classif1 .. 3       one cost head per hourglass; the heads are summed (output_1 .. output_3)

The disparity is the soft argmin of paper Eq. (2), d_hat = sum_d d * softmax(c_d),
over the cost upsampled to full resolution.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from labelgen.errors import ConfigError, ImageError

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SIZE_MULTIPLE = 16  # the hourglasses halve the 1/4-resolution volume twice
MIN_SIZE = 256  # branch1 average-pools 64 x 64 cells of the 1/4-resolution feature map
# The authors' notice for PyTorch >= 0.4.1 asks for align_corners=True in every upsampling.
ALIGN_CORNERS = True


def conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv2d without bias + BatchNorm2d; 'same' padding for odd kernels (official `convbn`)."""
    conv = nn.Conv2d(in_ch, out_ch, kernel, stride, padding=dilation * (kernel // 2), dilation=dilation, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(out_ch))


def conv_bn_3d(in_ch: int, out_ch: int, stride: int = 1) -> nn.Sequential:
    """Conv3d 3x3x3 without bias + BatchNorm3d (official `convbn_3d`)."""
    return nn.Sequential(nn.Conv3d(in_ch, out_ch, 3, stride, padding=1, bias=False), nn.BatchNorm3d(out_ch))


def deconv_bn_3d(in_ch: int, out_ch: int) -> nn.Sequential:
    """Transposed Conv3d 3x3x3 that doubles D, H and W exactly, + BatchNorm3d."""
    deconv = nn.ConvTranspose3d(in_ch, out_ch, 3, stride=2, padding=1, output_padding=1, bias=False)
    return nn.Sequential(deconv, nn.BatchNorm3d(out_ch))


class BasicBlock(nn.Module):
    """ResNet basic block as released: no ReLU after the residual sum."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, dilation: int):
        super().__init__()
        self.conv1 = nn.Sequential(conv_bn(in_ch, out_ch, 3, stride, dilation), nn.ReLU(inplace=True))
        self.conv2 = conv_bn(out_ch, out_ch, 3, 1, dilation)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B x C_in x H x W] -> [B x C_out x H/stride x W/stride]."""
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + shortcut


def residual_layer(in_ch: int, out_ch: int, blocks: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """`blocks` BasicBlocks; only the first one changes the stride or the channel count."""
    layers = [BasicBlock(in_ch, out_ch, stride, dilation)]
    layers += [BasicBlock(out_ch, out_ch, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def pyramid_branch(cell: int) -> nn.Sequential:
    """SPP branch: average over cell x cell bins, then 1x1 conv 128 -> 32 + ReLU."""
    return nn.Sequential(nn.AvgPool2d(cell, cell), conv_bn(128, 32, 1), nn.ReLU(inplace=True))


class FeatureExtraction(nn.Module):
    """Shared 2D CNN with dilated layers and spatial pyramid pooling (paper Sec. 3.1-3.2)."""

    def __init__(self):
        super().__init__()
        self.firstconv = nn.Sequential(  # paper conv0_1 .. conv0_3
            conv_bn(3, 32, 3, stride=2),
            nn.ReLU(inplace=True),
            conv_bn(32, 32, 3),
            nn.ReLU(inplace=True),
            conv_bn(32, 32, 3),
            nn.ReLU(inplace=True),
        )
        self.layer1 = residual_layer(32, 32, 3)
        self.layer2 = residual_layer(32, 64, 16, stride=2)
        self.layer3 = residual_layer(64, 128, 3)
        self.layer4 = residual_layer(128, 128, 3, dilation=2)
        self.branch1 = pyramid_branch(64)
        self.branch2 = pyramid_branch(32)
        self.branch3 = pyramid_branch(16)
        self.branch4 = pyramid_branch(8)
        self.lastconv = nn.Sequential(conv_bn(320, 128, 3), nn.ReLU(inplace=True), nn.Conv2d(128, 32, 1, bias=False))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """image: [B x 3 x H x W] -> features [B x 32 x H/4 x W/4]."""
        raw = self.layer2(self.layer1(self.firstconv(image)))  # [B x 64 x H/4 x W/4]
        skip = self.layer4(self.layer3(raw))  # [B x 128 x H/4 x W/4]
        size = skip.shape[-2:]
        pooled = [
            F.interpolate(branch(skip), size, mode="bilinear", align_corners=ALIGN_CORNERS)  # [B x 32 x H/4 x W/4]
            for branch in (self.branch4, self.branch3, self.branch2, self.branch1)
        ]
        return self.lastconv(torch.cat([raw, skip, *pooled], dim=1))  # 64 + 128 + 4 * 32 = 320 channels in


class Hourglass(nn.Module):
    """3D encoder-decoder 1/4 -> 1/16 -> 1/4 resolution with the links of paper Fig. 1 (stacked hourglass)."""

    def __init__(self, channels: int):
        super().__init__()
        wide = 2 * channels
        self.conv1 = nn.Sequential(conv_bn_3d(channels, wide, stride=2), nn.ReLU(inplace=True))
        self.conv2 = conv_bn_3d(wide, wide)
        self.conv3 = nn.Sequential(conv_bn_3d(wide, wide, stride=2), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(conv_bn_3d(wide, wide), nn.ReLU(inplace=True))
        self.conv5 = deconv_bn_3d(wide, wide)
        self.conv6 = deconv_bn_3d(wide, channels)

    def forward(
        self, x: torch.Tensor, presqu: torch.Tensor | None, postsqu: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: [B x C x D x H x W] (the 1/4-resolution volume).

        presqu: [B x 2C x D/2 x H/2 x W/2] or None, added after the first upsampling
            (None: this hourglass's own `pre`).
        postsqu: [B x 2C x D/2 x H/2 x W/2] or None, the previous hourglass's `post`, added after conv2.
        Returns out [B x C x D x H x W], pre and post [B x 2C x D/2 x H/2 x W/2].
        """
        pre = self.conv2(self.conv1(x))
        pre = F.relu(pre if postsqu is None else pre + postsqu)
        out = self.conv4(self.conv3(pre))  # [B x 2C x D/4 x H/4 x W/4]
        post = F.relu(self.conv5(out) + (pre if presqu is None else presqu))
        return self.conv6(post), pre, post


def cost_head() -> nn.Sequential:
    """32-channel volume -> one matching-cost channel (official `classif`)."""
    return nn.Sequential(conv_bn_3d(32, 32), nn.ReLU(inplace=True), nn.Conv3d(32, 1, 3, padding=1, bias=False))


def concat_cost_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """Concatenation cost volume (paper Sec. 3.3).

    left, right: [B x C x h x w] features. Returns [B x 2C x levels x h x w] where level d at column x holds
    left[..., x] and right[..., x - d]; zero where x < d.
    """
    b, c, h, w = left.shape
    volume = left.new_zeros(b, 2 * c, levels, h, w)
    for d in range(min(levels, w)):
        volume[:, :c, d, :, d:] = left[..., d:]
        volume[:, c:, d, :, d:] = right[..., : w - d]
    return volume


def soft_argmin(cost: torch.Tensor, max_disparity: int, size: tuple[int, int]) -> torch.Tensor:
    """Disparity regression, paper Eq. (2): sum_d d * softmax_d(c).

    cost: [B x 1 x D/4 x h x w], upsampled trilinearly to [B x max_disparity x H x W], size = (H, W).
    Returns [B x H x W] disparity in px, in [0, max_disparity - 1]. Like the release, the softmax is of +c
    (the network learned a similarity, not the paper's -c matching cost).
    """
    cost = F.interpolate(cost, (max_disparity, *size), mode="trilinear", align_corners=ALIGN_CORNERS)
    prob = F.softmax(cost.squeeze(1), dim=1)  # [B x max_disparity x H x W]
    levels = torch.arange(max_disparity, dtype=prob.dtype, device=prob.device)
    return torch.einsum("bdhw,d->bhw", prob, levels)


class PSMNet(nn.Module):
    """The stacked-hourglass PSMNet with the official module names (5,224,768 parameters)."""

    def __init__(self, max_disparity: int = 192):
        super().__init__()
        if max_disparity <= 0 or max_disparity % SIZE_MULTIPLE:
            raise ConfigError(f"PSMNet max_disparity must be a positive multiple of 16; found {max_disparity}")
        self.max_disparity = max_disparity
        self.feature_extraction = FeatureExtraction()
        self.dres0 = nn.Sequential(conv_bn_3d(64, 32), nn.ReLU(inplace=True), conv_bn_3d(32, 32), nn.ReLU(inplace=True))
        self.dres1 = nn.Sequential(conv_bn_3d(32, 32), nn.ReLU(inplace=True), conv_bn_3d(32, 32))
        self.dres2 = Hourglass(32)
        self.dres3 = Hourglass(32)
        self.dres4 = Hourglass(32)
        self.classif1 = cost_head()
        self.classif2 = cost_head()
        self.classif3 = cost_head()

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """left, right: [B x 3 x H x W] rectified images, RGB in [0, 1] normalised with ImageNet mean/std;
        H and W multiples of 16 and at least 256. Returns disparity [B x H x W] in px (x_right = x_left - d).
        """
        h, w = left.shape[-2:]
        if left.shape != right.shape or h % SIZE_MULTIPLE or w % SIZE_MULTIPLE or min(h, w) < MIN_SIZE:
            raise ValueError(
                f"PSMNet expects two equal [B x 3 x H x W] tensors, H and W multiples of {SIZE_MULTIPLE} "
                f"and >= {MIN_SIZE}; found {tuple(left.shape)} and {tuple(right.shape)}"
            )
        volume = concat_cost_volume(
            self.feature_extraction(left), self.feature_extraction(right), self.max_disparity // 4
        )  # [B x 64 x D/4 x H/4 x W/4]
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1 = out1 + cost0
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, pre1, post2)  # the release links pre1 (not pre2) here
        out3 = out3 + cost0
        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2  # [B x 1 x D/4 x H/4 x W/4]; training would supervise all three
        return soft_argmin(cost3, self.max_disparity, (h, w))


@dataclass(frozen=True)
class LoadReport:
    """What load_checkpoint read: the file, how many tensors it loaded, the other top-level entries."""

    path: Path
    tensors: int
    extras: tuple[str, ...]


def _read_state_dict(path: Path) -> tuple[dict[str, torch.Tensor], tuple[str, ...]]:
    """The state dict of a checkpoint file ({'state_dict': ...} or bare), 'module.' prefixes stripped."""
    if not path.is_file():
        raise ConfigError("PSMNet checkpoint file not found", path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch.load raises KeyError, UnpicklingError, RuntimeError, ... for foreign files
        reason = next(iter(str(error).strip().splitlines()), "")
        raise ConfigError(
            f"expected a PyTorch checkpoint of plain tensors; torch.load failed ({type(error).__name__}: {reason})",
            path,
        ) from None
    extras: tuple[str, ...] = ()
    if isinstance(payload, dict) and "state_dict" in payload:
        extras = tuple(str(k) for k in payload if k != "state_dict")
        payload = payload["state_dict"]
    if not isinstance(payload, dict) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise ConfigError("expected {'state_dict': {name: tensor}} or a bare {name: tensor} state dict", path)
    return {str(k).removeprefix("module."): v for k, v in payload.items()}, extras


def _mismatch(model: nn.Module, state: dict[str, torch.Tensor]) -> str:
    """'' if state fits model strictly, else a summary of missing, unexpected and mis-shaped tensors."""
    expected = model.state_dict()
    # BatchNorm fills num_batches_tracked itself for checkpoints older than PyTorch 0.4.1.
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    parts = [
        f"{len(names)} {label}: {', '.join(names[:5])}{', ...' if len(names) > 5 else ''}"
        for label, names in (("missing", missing), ("unexpected", unexpected), ("with a wrong shape", shapes))
        if names
    ]
    return "; ".join(parts)


def load_checkpoint(model: PSMNet, path: str | Path) -> LoadReport:
    """Load an official PSMNet checkpoint (or a bare state dict) into model, strictly.

    Raises ConfigError naming the file when it is unreadable or its tensors do not fit the model.
    """
    path = Path(path)
    state, extras = _read_state_dict(path)
    problems = _mismatch(model, state)
    if problems:
        raise ConfigError(f"checkpoint does not fit the stacked-hourglass PSMNet: {problems}", path)
    model.load_state_dict(state, strict=True)
    logger.info("loaded %d tensors from %s", len(state), path)
    return LoadReport(path=path, tensors=len(state), extras=extras)


def torch_device(name: str) -> torch.device:
    """'auto' (cuda where there is one, else cpu), 'cpu' or 'cuda[:N]' as a torch.device; ConfigError if
    CUDA is asked for but not available."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError(f"expected a torch device such as 'cpu' or 'cuda'; found '{name}'") from None
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"expected device 'cpu' or 'cuda'; found '{name}'")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device '{name}' asked for, but this PyTorch build sees no CUDA device")
    return device


class PsmnetMatcher:
    """PSMNet on numpy stereo pairs, in eval mode on one device."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu", max_disparity: int = 192):
        self.device = torch_device(device)
        self.model = PSMNet(max_disparity)
        self.report = load_checkpoint(self.model, checkpoint)
        self.model.to(self.device).eval()

    @staticmethod
    @functools.lru_cache(maxsize=4)
    def cached(checkpoint: str | Path, device: str = "cpu", max_disparity: int = 192) -> PsmnetMatcher:
        """One matcher per (checkpoint path, device, max_disparity); the file is read once."""
        return PsmnetMatcher(checkpoint, device, max_disparity)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """left, right: (H, W) grey or (H, W, 3) RGB uint8, rectified. Returns (H, W) float32 disparity in px;
        NaN where the match x - d would fall left of the right image.

        After normalisation the pair is zero-padded at the top and right (as the authors' test script does,
        which keeps the x coordinates) to multiples of 16, at least 256, and the disparity is cropped back.
        """
        left, right = _checked(left, right)
        h, w = left.shape[:2]
        pad_top, pad_right = _padded(h) - h, _padded(w) - w
        images = [F.pad(self._tensor(image), (0, pad_right, pad_top, 0)) for image in (left, right)]
        with torch.no_grad():
            disparity = self.model(*images)[0, pad_top:, :w].cpu().numpy().astype(np.float32)  # (H, W)
        disparity[disparity > np.arange(w, dtype=np.float32)] = np.nan
        return disparity

    def _tensor(self, image: np.ndarray) -> torch.Tensor:
        """(H, W, 3) uint8 RGB -> [1 x 3 x H x W] float32, ImageNet-normalised, on the device."""
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        return (x - mean) / std


def _padded(n: int) -> int:
    """The smallest size >= n that PSMNet accepts: a multiple of 16, at least 256."""
    return max(MIN_SIZE, -(-n // SIZE_MULTIPLE) * SIZE_MULTIPLE)


def _checked(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both images as (H, W, 3) uint8; ImageError unless they are equal-sized grey or RGB uint8."""
    for image in (left, right):
        if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ImageError(f"PSMNet expects (H, W) or (H, W, 3) uint8 images; found {image.shape} {image.dtype}")
    if left.shape != right.shape:
        raise ImageError(f"stereo images differ in shape: left {left.shape}, right {right.shape}")
    if left.ndim == 2:
        return np.repeat(left[..., None], 3, axis=2), np.repeat(right[..., None], 3, axis=2)
    return left, right
