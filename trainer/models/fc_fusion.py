"""FC-Fusion (paper Sec. III-D): [IMU-se3, flattened OFF] -> VIO-se3.

Paper layout: d0.5, f(6 + OFF)-4096-R, d0.5, 4096-1024-R, 1024-128-R, 128-32-R, 32-6.

A third, also one setting away (ModelConfig.fusion_flow): a predicted flow map, flattened, enters
beside the OFF, after the input dropout (0 features: the paper's input).

Two departures, each one setting away (ModelConfig.fusion_residual): IMU-se3
(omega ~0.01 rad) enters standardised by the training labels' statistics
(``se3_mean`` / ``se3_std``) and outside the input dropout, which then drops
OFF features only; and the network predicts a correction on top of IMU-se3
(VIO-se3 = IMU-se3 + se3_std * out) instead of the whole motion. Without the
residual the output is still de-standardised (se3_mean + se3_std * out); with
the statistics never set (0 / 1) and ``residual=False`` this is the paper's layer.
"""

from __future__ import annotations

import torch
from torch import nn


class FCFusion(nn.Module):
    """Dropout on the input, fully connected ReLU layers (dropout after the first), a linear 6-vector out.

    VO-F (no IMU) uses its own layout: ``imu_features=0`` drops the 6 IMU
    inputs from the first layer rather than feeding zeros to dead weights.
    """

    def __init__(
        self,
        off_features: int,
        widths: tuple[int, ...],
        imu_features: int = 6,
        dropout: float = 0.5,
        residual: bool = False,
        flow_features: int = 0,
    ) -> None:
        super().__init__()
        self.imu_features, self.flow_features = imu_features, flow_features
        self.residual = residual and imu_features > 0
        layers: list[nn.Module] = [nn.Dropout(dropout)]
        c = off_features + imu_features + flow_features
        for i, width in enumerate(widths):
            layers += [nn.Linear(c, width), nn.ReLU(inplace=True)]
            if i == 0:
                layers.append(nn.Dropout(dropout))
            c = width
        layers.append(nn.Linear(c, 6))
        self.layers = nn.Sequential(*layers)
        if self.residual:  # start as IMU-se3: vision earns its corrections
            nn.init.zeros_(self.layers[-1].weight)
            nn.init.zeros_(self.layers[-1].bias)
        self.register_buffer("se3_mean", torch.zeros(6))
        self.register_buffer("se3_std", torch.ones(6))

    @property
    def first(self) -> nn.Linear:
        """The (6 + C*h*w) -> widths[0] layer, 126 M parameters in the paper configuration at 640x192."""
        return self.layers[1]

    def forward(
        self, imu_se3: torch.Tensor | None, off: torch.Tensor, flow: torch.Tensor | None = None
    ) -> torch.Tensor:
        """imu_se3: [B x 6] (None when imu_features == 0), off: [B x C x h x w], flow: [B x 2 x h_s x w_s]
        (flow_features values; None or empty when 0) -> vio_se3: [B x 6] [omega, rho]."""
        x = off.flatten(1)  # [B x C*h*w]
        flow = x.new_zeros(x.shape[0], 0) if flow is None else flow.flatten(1)  # [B x flow_features], never dropped
        if flow.shape[1] != self.flow_features:
            raise ValueError(f"FC-Fusion reads {self.flow_features} flow values, found {flow.shape[1]}")
        dropout, rest = self.layers[0], self.layers[1:]
        if not self.residual:  # the paper: one dropout (layers[0]) over [IMU-se3, OFF]
            x = x if not self.imu_features else torch.cat([imu_se3, x], 1)  # [B x 6 + C*h*w]
            return rest(torch.cat([dropout(x), flow], 1)) * self.se3_std + self.se3_mean
        imu_std = (imu_se3 - self.se3_mean) / self.se3_std  # [B x 6], standardised, never dropped
        out = rest(torch.cat([imu_std, dropout(x), flow], 1))  # [B x 6]
        return imu_se3 + out * self.se3_std
