"""DeepVIO losses (paper Sec. III-E, eqs. 11-13): L = L_flow + L_IMU + L_VIO.

L_flow: endpoint error against the synthetic 2D flow labels at every predicted scale. The
label is pooled onto each prediction grid over its valid pixels only (a cell is valid when at
least ``min_valid_fraction`` of its area is, as labelgen's resize_labels) and its vectors are
scaled into that grid's pixels, as the predictions are (trainer.models.cnn_flow). The error is
then expressed back in label pixels, so all scales read in the same unit and the finest term is
the EPE in label pixels at that scale. Terms are means over valid cells (the paper writes a
sum over pixels; a mean keeps the weight independent of resolution and batch size).
L_IMU, L_VIO: |omega - omega^|_1 + beta |rho - rho^|_1 against Stereo-se3 [omega, rho], mean
over valid pairs. Invalid pairs carry no pose loss and no flow loss (their flow label was
synthesised from the rejected registration); invalid pixels carry no flow loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class LossConfig:
    """beta_imu, beta_vio: the paper's beta and beta' on the translation term (no values published).

    flow_weights: per predicted scale, coarse to fine (default strides 64, 32, 16, 8, 4): FlowNet's
    weights (0.32, 0.08, 0.02, 0.01, 0.005) on per-pixel sums are (1, 1, 1, 2, 4) on means;
    scaled so the finest scale has weight 1.
    """

    beta_imu: float = 1.0
    beta_vio: float = 1.0
    flow_weights: tuple[float, ...] = (0.25, 0.25, 0.25, 0.5, 1.0)
    min_valid_fraction: float = 0.5

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        if min(self.beta_imu, self.beta_vio, *self.flow_weights, 0.0) < 0 or not 0 <= self.min_valid_fraction <= 1:
            return [
                "loss needs non-negative betas and flow_weights and 0 <= min_valid_fraction <= 1; found "
                f"{self.beta_imu}, {self.beta_vio}, {self.flow_weights}, {self.min_valid_fraction}"
            ]
        return []


def pool_flow(
    flow: torch.Tensor, valid: torch.Tensor, size: tuple[int, int], min_valid_fraction: float = 0.5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Valid-aware area pooling of a flow label onto a coarser grid.

    flow: [N x 2 x H x W] px at the label resolution; valid: [N x H x W] bool; size: (h, w)
    -> (flow [N x 2 x h x w] px of the (h, w) grid, valid [N x h x w] bool). Values under invalid
    pixels never reach the output (they may be anything, NaN included).
    """
    weight = valid[:, None].to(flow.dtype)  # [N x 1 x H x W]
    safe = torch.where(valid[:, None], flow, torch.zeros_like(flow))
    den = F.adaptive_avg_pool2d(weight, size)
    num = F.adaptive_avg_pool2d(safe, size)
    pooled = num / den.clamp_min(torch.finfo(flow.dtype).tiny)
    scale = flow.new_tensor([size[1] / flow.shape[-1], size[0] / flow.shape[-2]])[:, None, None]
    ok = den[:, 0] >= min_valid_fraction
    return torch.where(ok[:, None], pooled * scale, torch.zeros_like(pooled)), ok


def flow_loss(
    flows: list[torch.Tensor], target: torch.Tensor, valid: torch.Tensor, config: LossConfig
) -> dict[str, torch.Tensor]:
    """Multi-scale EPE. flows: coarse to fine [... x 2 x h_i x w_i] (px of each grid);
    target: [... x 2 x H x W] px at the label resolution; valid: [... x H x W] bool
    -> {"flow": weighted sum, "flow_{h}x{w}": EPE in label px at each scale}."""
    if len(flows) != len(config.flow_weights):
        raise ValueError(f"{len(config.flow_weights)} flow weights for {len(flows)} predicted scales")
    target = target.flatten(0, -4).to(flows[-1].dtype)  # [N x 2 x H x W]
    valid = valid.flatten(0, -3)  # [N x H x W]
    H, W = target.shape[-2:]
    terms, total = {}, flows[-1].new_zeros(())
    for pred, weight in zip(flows, config.flow_weights, strict=True):
        pred = pred.flatten(0, -4)
        h, w = pred.shape[-2:]
        label, ok = pool_flow(target, valid, (h, w), config.min_valid_fraction)
        to_label_px = pred.new_tensor([W / w, H / h])[:, None, None]
        epe = ((pred - label) * to_label_px).norm(dim=1)  # [N x h x w]
        term = torch.where(ok, epe, torch.zeros_like(epe)).sum() / ok.sum().clamp_min(1)
        terms[f"flow_{h}x{w}"] = term
        total = total + weight * term
    return {"flow": total, **terms}


def pose_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, beta: float) -> torch.Tensor:
    """|omega - omega^|_1 + beta |rho - rho^|_1 (eqs. 11, 12), mean over valid pairs.

    pred, target: [... x 6] [omega, rho]; valid: [...] bool -> scalar (0 when no pair is valid).
    """
    target = torch.where(valid[..., None], target.to(pred.dtype), pred.detach())  # NaN labels stay out of grads
    err = (pred - target).abs()
    per_pair = err[..., :3].sum(-1) + beta * err[..., 3:].sum(-1)
    return torch.where(valid, per_pair, torch.zeros_like(per_pair)).sum() / valid.sum().clamp_min(1)


def deepvio_loss(
    out: dict,
    flow: torch.Tensor,
    flow_valid: torch.Tensor,
    se3: torch.Tensor,
    valid_pair: torch.Tensor,
    config: LossConfig | None = None,
    imu_valid: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """L = L_flow + L_IMU + L_VIO (eq. 13) for one DeepVIO output dict.

    out: DeepVIO.forward's dict (flows, imu_se3 (None for VO-F), vio_se3); flow: [B x T x 2 x H x W]
    label px (PairLabel.flow is (H, W, 2): permute); flow_valid: [B x T x H x W] bool (PairLabel.valid,
    which already excludes dynamic pixels); se3: [B x T x 6] Stereo-se3; valid_pair: [B x T] bool.
    imu_valid: [B x T] bool, pairs whose IMU interval is usable (None: all); L_IMU skips the others.
    -> {"total", "flow", "flow_{h}x{w}"..., "imu", "vio"}; "imu" is 0 for VO-F, "flow" 0 without flows
    (the IMU-only baseline).
    """
    config = config or LossConfig()
    valid_pair = valid_pair.bool()
    pixels = flow_valid.bool() & valid_pair[..., None, None]
    vio = out["vio_se3"]
    terms = flow_loss(out["flows"], flow, pixels, config) if out["flows"] else {"flow": vio.new_zeros(())}
    terms["vio"] = pose_loss(vio, se3, valid_pair, config.beta_vio)
    imu = out["imu_se3"]
    imu_pairs = valid_pair if imu_valid is None else valid_pair & imu_valid.bool()
    terms["imu"] = vio.new_zeros(()) if imu is None else pose_loss(imu, se3, imu_pairs, config.beta_imu)
    terms["total"] = terms["flow"] + terms["imu"] + terms["vio"]
    return terms
