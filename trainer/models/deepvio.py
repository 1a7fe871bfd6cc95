"""DeepVIO (paper Sec. III, Fig. 2a): CNN-Flow + LSTM-IMU + FC-Fusion over a window, with the status update.

Per pair t of a window: CNN-Flow gives flows and the OFF; LSTM-IMU gives
IMU-se3 from the pair's IMU samples and the bias state S_t; FC-Fusion gives
VIO-se3 from [IMU-se3, OFF]; the status update (eqs. 8-10) re-estimates S
from the feedback between IMU-se3(S) and VIO-se3 and hands it to pair t+1.
Ablations (paper Sec. IV): VIO-U (default), VIO-N (``status_update=False``),
VO-F (``use_imu=False``); and the IMU-only baseline (``use_vision=False``): LSTM-IMU
alone, trained on its own, whose IMU-se3 is its output.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields

import torch
from torch import nn

from labelgen.core import configtree
from trainer import se3
from trainer.models.cnn_flow import PAPER_DECODER, PAPER_ENCODER, CNNFlow
from trainer.models.fc_fusion import FCFusion
from trainer.models.lstm_imu import LSTMIMU


@dataclass(frozen=True)
class StatusUpdateConfig:
    """Gradient re-estimation of S (eqs. 8-10). The paper gives no values; these defaults are ours.

    sigma: diagonal of the information matrix Sigma_I over [e_R (3) rad, e_p (3) m];
    huber_delta: Huber threshold on the Mahalanobis norm sqrt(e^T Sigma e);
    bound: (accelerometer m/s^2, gyroscope rad/s) limits on |S| per component, applied after every
    update (0: unbounded, as the paper). Without a bound S drifts without limit over a long sequence.
    """

    iterations: int = 5
    step_size: float = 1.0
    huber_delta: float = 1.0
    sigma: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    bound: tuple[float, float] = (0.0, 0.0)

    def problems(self) -> list[str]:
        out = []
        if self.iterations < 0:
            out.append(f"status.iterations must be >= 0, found {self.iterations}")
        if not self.step_size > 0 or not self.huber_delta > 0:
            out.append(f"status step_size and huber_delta must be > 0, found {self.step_size}, {self.huber_delta}")
        if len(self.sigma) != 6 or any(not s >= 0 for s in self.sigma):
            out.append(f"status.sigma must be 6 non-negative weights, found {self.sigma}")
        if len(self.bound) != 2 or any(not b >= 0 for b in self.bound):
            out.append(f"status.bound must be 2 non-negative limits (accel, gyro), found {self.bound}")
        return out

    def clamp(self, S: torch.Tensor) -> torch.Tensor:
        """S [B x 6] limited to the bound (components whose bound is 0 are left free)."""
        a, g = self.bound
        if not a and not g:
            return S
        limit = S.new_tensor([a or math.inf] * 3 + [g or math.inf] * 3)
        return torch.maximum(torch.minimum(S, limit), -limit)


@dataclass(frozen=True)
class ModelConfig:
    """The DeepVIO architecture; layer sizes follow from the input resolution.

    Departures from the paper, each one setting away (README, "Training"): lstm_dropout 0 (paper 0.5,
    which removes most of a 6-unit LSTM's signal); normalise: standardise the IMU input and the se3
    outputs by training-data statistics (paper: raw); fusion_residual: FC-Fusion corrects IMU-se3 and
    its input dropout spares IMU-se3 (paper: predicts VIO-se3 from [IMU-se3, OFF] behind one dropout);
    imu_skip: a linear path from the mean IMU reading to IMU-se3 beside LSTM-IMU (paper: LSTM only);
    bias_input: how S enters LSTM-IMU: 'concat' (the paper: 6 inputs beside the readings) or 'subtract'
    (the readings less S: S can only act as the bias it stands for);
    off_norm: InstanceNorm in the blocks that make the OFF (paper: every block); fusion_flow: the stride of
    the predicted flow map that FC-Fusion reads beside the OFF (0: none, the paper), so that the motion
    is regressed from a measured flow as well as from the OFF.

    encoder: (kernel, stride, channels) per Conv-InstanceNorm-ReLU layer; decoder: up-convolution
    widths coarse to fine (4 levels: flows at strides 64..4). The OFF is
    encoder[-1].channels x height/64 x width/64, so height and width must be multiples of the
    total encoder stride (64): 640x192 -> 1024 x 3 x 10 and a first fusion layer 30,726 -> 4096.
    in_channels: 2 (grey pair), 6 (RGB pair) or 0: the shards' (training resolves it from the first
    shard and records it); a model built without shards then takes the paper's RGB pair (``channels``).
    """

    height: int = 192
    width: int = 640
    in_channels: int = 0
    encoder: tuple[tuple[int, int, int], ...] = PAPER_ENCODER
    decoder: tuple[int, ...] = PAPER_DECODER
    imu_dim: int = 6
    lstm_hidden: int = 6
    lstm_layers: int = 2
    lstm_dropout: float = 0.0
    fusion: tuple[int, ...] = (4096, 1024, 128, 32)
    fusion_dropout: float = 0.5
    fusion_residual: bool = True
    normalise: bool = True
    imu_skip: bool = True
    bias_input: str = "concat"
    off_norm: bool = False
    fusion_flow: int = 0
    use_imu: bool = True
    use_vision: bool = True
    status_update: bool = True
    status: StatusUpdateConfig = field(default_factory=StatusUpdateConfig)

    def __post_init__(self) -> None:
        configtree.validate(self, ValueError)  # also on its own: DeepVIO(...) takes a ModelConfig directly

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        out = self.status.problems()
        if self.in_channels not in (0, 2, 6):
            out.append(f"in_channels must be 2 (grey pair), 6 (RGB pair) or 0 (the shards'), found {self.in_channels}")
        s = self.stride
        if self.height % s or self.width % s or self.height <= 0 or self.width <= 0:
            out.append(
                f"height and width must be positive multiples of the encoder stride {s}, found height "
                f"{self.height}, width {self.width} (multiples below: {self.height // s * s}, {self.width // s * s})"
            )
        n = len(self.encoder)
        strides = sum(i == n - 1 or self.encoder[i + 1][1] != 1 for i in range(n))  # encoder skips
        if len(self.decoder) >= strides:
            out.append(f"{len(self.decoder)} decoder levels need more than the encoder's {strides} strides")
        flow_strides = [s // 2**k for k in range(len(self.decoder) + 1)]
        if self.fusion_flow and self.fusion_flow not in flow_strides:
            out.append(
                f"fusion_flow must be 0 or one of the predicted flows' strides {flow_strides}, found {self.fusion_flow}"
            )
        if self.bias_input not in ("concat", "subtract"):
            out.append(f"bias_input must be 'concat' or 'subtract', found '{self.bias_input}'")
        if self.status_update and not self.use_imu:
            out.append("status_update needs use_imu (VO-F has no IMU state to update)")
        if not self.use_vision and (not self.use_imu or self.status_update):
            out.append("use_vision=false (the IMU-only baseline) needs use_imu=true and status_update=false")
        return out

    @property
    def channels(self) -> int:
        """Input channels of the network: in_channels, or 6 (the paper's RGB pair) where it is 0."""
        return self.in_channels or 6

    @property
    def stride(self) -> int:
        return math.prod(stride for _, stride, _ in self.encoder)

    @property
    def off_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of the OFF."""
        return self.encoder[-1][2], self.height // self.stride, self.width // self.stride

    @property
    def fusion_flow_level(self) -> int | None:
        """Index (coarse to fine) of the flow map FC-Fusion reads, None without one."""
        return int(math.log2(self.stride // self.fusion_flow)) if self.fusion_flow else None

    @property
    def fusion_flow_features(self) -> int:
        """Values of that flow map: 2 x (H / s) x (W / s)."""
        return 2 * (self.height // self.fusion_flow) * (self.width // self.fusion_flow) if self.fusion_flow else 0

    @classmethod
    def small(cls, **overrides) -> ModelConfig:
        """CPU-friendly variant for tests and demos: widths / 8, fusion (256, 64, 32, 16), input 128x320."""
        base = dict(
            height=128,
            width=320,
            encoder=tuple((k, s, c // 8) for k, s, c in PAPER_ENCODER),
            decoder=tuple(c // 8 for c in PAPER_DECODER),
            fusion=(256, 64, 32, 16),
        )
        return cls(**{**base, **overrides})

    def to_dict(self) -> dict:
        """JSON types, for checkpoints."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> ModelConfig:
        """Inverse of :meth:`to_dict` (lists back to tuples); unknown keys raise."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown model config keys {unknown}; expected some of {sorted(known)}")
        v = dict(values)
        for name in ("encoder", "decoder", "fusion"):
            if name in v:
                v[name] = tuple(tuple(x) if isinstance(x, list) else x for x in v[name])
        if "status" in v:
            status = dict(v["status"])
            status["sigma"] = tuple(status.get("sigma", StatusUpdateConfig.sigma))
            status["bound"] = tuple(status.get("bound", StatusUpdateConfig.bound))
            v["status"] = StatusUpdateConfig(**status)
        return cls(**v)


def huber(s: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber kernel on a squared error s >= 0 (g2o RobustKernelHuber).

    s if s <= delta^2, else 2 delta sqrt(s) - delta^2: quadratic in the error norm, then linear.
    """
    return torch.where(s <= delta**2, s, 2 * delta * s.clamp_min(delta**2).sqrt() - delta**2)


def status_cost(imu_se3: torch.Tensor, vio_se3: torch.Tensor, sigma: torch.Tensor, delta: float) -> torch.Tensor:
    """rho([e_R, e_p]^T Sigma [e_R, e_p]) per pair (eqs. 8-10).

    imu_se3, vio_se3: [B x 6] [omega, rho]; sigma: [6] diagonal of Sigma_I -> [B].
    e_R = Log(dR_LSTM^T dR_VIO) (eq. 9); e_p = dp_VIO - dp_LSTM (eq. 10), dp the translation of exp(se3).
    """
    T_imu, T_vio = se3.exp(imu_se3), se3.exp(vio_se3)
    e_R = se3.so3_log(T_imu[:, :3, :3].transpose(-1, -2) @ T_vio[:, :3, :3])
    e_p = T_vio[:, :3, 3] - T_imu[:, :3, 3]
    e = torch.cat([e_R, e_p], -1)  # [B x 6]
    return huber((e * e * sigma).sum(-1), delta)


def update_status(
    imu_se3_of: Callable[[torch.Tensor], torch.Tensor],
    bias: torch.Tensor,
    vio_se3: torch.Tensor,
    config: StatusUpdateConfig,
) -> torch.Tensor:
    """A few gradient steps on S of the status cost (eq. 8); returns the new S, detached.

    imu_se3_of: S [B x 6] -> IMU-se3 [B x 6] (LSTM-IMU on this pair's samples); bias: [B x 6] the S it
    was fed; vio_se3: [B x 6] the target, detached here; every step is limited to config.bound. Only
    S gets gradients (autograd.grad with create_graph=False): the update is an estimator inside the
    forward, training does not backpropagate through it. Works under torch.no_grad (not torch.inference_mode).
    """
    target = vio_se3.detach()
    sigma = target.new_tensor(config.sigma)
    S = bias.detach()
    with torch.enable_grad():
        for _ in range(config.iterations):
            S = S.requires_grad_(True)
            cost = status_cost(imu_se3_of(S), target, sigma, config.huber_delta).sum()  # pairs are independent
            (grad,) = torch.autograd.grad(cost, S)
            S = config.clamp(S - config.step_size * grad).detach()
    return S


@contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    """Temporarily disable dropout, so that the update minimises one deterministic cost."""
    was_training = module.training
    module.train(False)
    try:
        yield
    finally:
        module.train(was_training)


class DeepVIO(nn.Module):
    """The full network over a window of T consecutive pairs."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or ModelConfig()
        self.cnn_flow = (
            CNNFlow(config.channels, config.encoder, config.decoder, config.off_norm) if config.use_vision else None
        )
        self.imu_net = (
            LSTMIMU(
                config.imu_dim,
                config.lstm_hidden,
                config.lstm_layers,
                config.lstm_dropout,
                config.imu_skip,
                config.bias_input == "subtract",
            )
            if config.use_imu
            else None
        )
        c, h, w = config.off_shape
        self.fusion = (
            FCFusion(
                c * h * w,
                config.fusion,
                6 if config.use_imu else 0,
                config.fusion_dropout,
                config.fusion_residual,
                config.fusion_flow_features,
            )
            if config.use_vision
            else None
        )

    def set_statistics(self, imu_mean, imu_std, se3_mean, se3_std, preintegration=None, intervals=0.0) -> None:
        """Training-data statistics (each a 6-vector: [accel, gyro] readings, [omega, rho] labels) that
        standardise LSTM-IMU's input and both heads' outputs; kept in the state dict. preintegration:
        the least-squares start of LSTM-IMU's skip path; intervals: IMU sampling intervals of a
        training pair, which scales IMU-se3 over longer pairs (trainer.stats, trainer.models.lstm_imu)."""
        if self.imu_net is not None:
            self.imu_net.set_statistics(imu_mean, imu_std, se3_mean, se3_std, preintegration, intervals)
        if self.fusion is not None:
            self.fusion.se3_mean.copy_(torch.as_tensor(se3_mean, dtype=torch.float32))
            self.fusion.se3_std.copy_(torch.as_tensor(se3_std, dtype=torch.float32))

    def forward(
        self,
        frames: torch.Tensor,
        imu: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
        hidden: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> dict:
        """frames: [B x T x 2C x H x W] pair images (previous, current on channels), in [0, 1] or normalised;
        imu: [B x T x N x 6] per pair [accel, gyro] samples (ignored, may be None, when use_imu is False);
        bias: [B x 6] initial S = [b_a, b_g] (None: zeros); hidden: LSTM (h, c) from the previous window.

        Returns a dict:
          flows: list, coarse to fine, of [B x T x 2 x h_i x w_i] (px of each grid, see cnn_flow; empty
          for the IMU-only baseline, whose vio_se3 is its imu_se3);
          vio_se3: [B x T x 6]; imu_se3: [B x T x 6]; bias: [B x T x 6], the S each pair was fed;
          next_bias: [B x 6], S after the last update; hidden: LSTM state after the window (not detached:
          detach it before feeding the next window to truncate backpropagation through time).
          The last four are None for VO-F.
        """
        B, T = self._check(frames, imu)
        if self.cnn_flow is None:  # the IMU-only baseline
            return self._imu_only(imu, bias, hidden)
        flows, off = self.cnn_flow(frames.flatten(0, 1))  # the encoder has no state: all B*T pairs at once
        flows = [f.unflatten(0, (B, T)) for f in flows]
        off = off.unflatten(0, (B, T))  # [B x T x C x h x w]
        level = self.config.fusion_flow_level
        fused = flows[level] if level is not None else off.new_zeros(B, T, 0)  # [B x T x 2 x h_s x w_s]
        if self.imu_net is None:
            vio = self.fusion(None, off.flatten(0, 1), fused.flatten(0, 1)).unflatten(0, (B, T))
            return dict(flows=flows, vio_se3=vio, imu_se3=None, bias=None, next_bias=None, hidden=None)
        S = frames.new_zeros(B, 6) if bias is None else bias.detach()
        imu_se3, vio_se3, biases = [], [], []
        for t in range(T):
            biases.append(S)
            x, h_next = self.imu_net(imu[:, t], S, hidden)
            vio_se3.append(self.fusion(x, off[:, t], fused[:, t]))
            imu_se3.append(x)
            if self.config.status_update:  # a pair without IMU readings tells nothing about the bias
                seen = torch.isfinite(imu[:, t]).flatten(1).all(1, keepdim=True)  # [B x 1]
                S = torch.where(seen, self._update(imu[:, t], S, hidden, vio_se3[-1]), S)
            hidden = h_next
        vio_se3, imu_se3, biases = (torch.stack(xs, 1) for xs in (vio_se3, imu_se3, biases))  # [B x T x 6]
        return dict(flows=flows, vio_se3=vio_se3, imu_se3=imu_se3, bias=biases, next_bias=S, hidden=hidden)

    def _imu_only(self, imu: torch.Tensor, bias: torch.Tensor | None, hidden) -> dict:
        """LSTM-IMU over the window with S held (zeros unless given): IMU-se3 is also the output."""
        B, T = imu.shape[:2]
        S = imu.new_zeros(B, 6) if bias is None else bias.detach()
        out = []
        for t in range(T):
            x, hidden = self.imu_net(imu[:, t], S, hidden)
            out.append(x)
        se3 = torch.stack(out, 1)  # [B x T x 6]
        return dict(flows=[], vio_se3=se3, imu_se3=se3, bias=S[:, None].expand(B, T, 6), next_bias=S, hidden=hidden)

    def _update(self, imu: torch.Tensor, S: torch.Tensor, hidden, vio_se3: torch.Tensor) -> torch.Tensor:
        """S for the next pair from this pair's IMU samples [B x N x 6], incoming LSTM state and VIO-se3 [B x 6]."""
        hidden = None if hidden is None else tuple(h.detach() for h in hidden)
        with _eval_mode(self.imu_net):
            return update_status(lambda s: self.imu_net(imu, s, hidden)[0], S, vio_se3, self.config.status)

    def _check(self, frames: torch.Tensor, imu: torch.Tensor | None) -> tuple[int, int]:
        """Shapes at the boundary; returns (B, T)."""
        c = self.config
        want = (c.channels, c.height, c.width)
        if frames.ndim != 5 or tuple(frames.shape[2:]) != want:
            raise ValueError(f"frames must be [B x T x {want[0]} x {want[1]} x {want[2]}], found {list(frames.shape)}")
        B, T = frames.shape[:2]
        if self.imu_net is not None and (imu is None or imu.ndim != 4 or tuple(imu.shape[:2]) != (B, T)):
            found = None if imu is None else list(imu.shape)
            raise ValueError(f"imu must be [{B} x {T} x N x {c.imu_dim}], found {found}")
        if self.imu_net is not None and imu.shape[-1] != c.imu_dim:
            raise ValueError(f"imu must be [{B} x {T} x N x {c.imu_dim}], found {list(imu.shape)}")
        return B, T
