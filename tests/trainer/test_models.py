"""DeepVIO networks: shapes, the paper's layer sizes, the status update (eqs. 8-10) and the losses (eqs. 11-13)."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from trainer.losses import LossConfig, deepvio_loss, flow_loss, pool_flow, pose_loss
from trainer.models import (
    LSTMIMU,
    CNNFlow,
    DeepVIO,
    FCFusion,
    ModelConfig,
    StatusUpdateConfig,
    resize_flow,
    status_cost,
    update_status,
)

TINY = dict(height=64, width=128)  # small widths at the smallest resolution the stride-64 encoder takes


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ---------------------------------------------------------------- shapes


def test_cnn_flow_shapes_small():
    cfg = ModelConfig.small()
    net = CNNFlow(cfg.channels, cfg.encoder, cfg.decoder)
    flows, off = net(torch.rand(2, 6, 128, 320))
    assert off.shape == (2, 128, 2, 5) == (2, *cfg.off_shape)
    assert [tuple(f.shape) for f in flows] == [(2, 2, 128 // s, 320 // s) for s in (64, 32, 16, 8, 4)]


def test_grey_pairs_take_two_channels():
    cfg = ModelConfig.small(in_channels=2, **TINY)
    flows, off = CNNFlow(2, cfg.encoder, cfg.decoder)(torch.rand(1, 2, 64, 128))
    assert off.shape == (1, *cfg.off_shape) and flows[-1].shape == (1, 2, 16, 32)


def test_lstm_imu_shapes_and_hidden_state():
    net = LSTMIMU(dropout=0.5)  # the paper's value (ModelConfig defaults to 0)
    x, (h, c) = net(torch.randn(3, 11, 6), torch.zeros(3, 6))
    assert x.shape == (3, 6) and h.shape == c.shape == (2, 3, 6)
    assert net.lstm.input_size == 12 and net.lstm.hidden_size == 6 and net.lstm.dropout == 0.5
    x2, _ = net(torch.randn(3, 11, 6), torch.zeros(3, 6), (h, c))
    assert x2.shape == (3, 6)


def test_fc_fusion_shapes():
    net = FCFusion(128 * 2 * 5, (256, 64, 32, 16))
    assert net(torch.randn(4, 6), torch.randn(4, 128, 2, 5)).shape == (4, 6)
    assert net.first.in_features == 6 + 1280
    vo = FCFusion(1280, (256, 64, 32, 16), imu_features=0)
    assert vo(None, torch.randn(4, 128, 2, 5)).shape == (4, 6) and vo.first.in_features == 1280


def test_deepvio_window_shapes_small():
    cfg = ModelConfig.small()
    out = DeepVIO(cfg)(torch.rand(1, 2, 6, 128, 320), torch.randn(1, 2, 11, 6))
    assert [tuple(f.shape) for f in out["flows"]] == [(1, 2, 2, 128 // s, 320 // s) for s in (64, 32, 16, 8, 4)]
    for key in ("vio_se3", "imu_se3", "bias"):
        assert out[key].shape == (1, 2, 6), key
    assert out["next_bias"].shape == (1, 6) and out["hidden"][0].shape == (2, 1, 6)


def test_resize_flow_scales_vectors():
    flow = torch.tensor([3.0, -2.0])[None, :, None, None].expand(1, 2, 4, 8)
    up = resize_flow(flow, (8, 32))
    torch.testing.assert_close(up, torch.tensor([12.0, -4.0])[None, :, None, None].expand(1, 2, 8, 32))


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="multiples of the encoder stride 64, found height 480.*below: 448, 640"):
        ModelConfig(height=480, width=640)
    with pytest.raises(ValueError, match="status_update needs use_imu"):
        ModelConfig(use_imu=False)
    with pytest.raises(ValueError, match="in_channels"):
        ModelConfig(in_channels=3)
    with pytest.raises(ValueError, match="frames must be"):
        DeepVIO(ModelConfig.small(**TINY))(torch.rand(1, 1, 6, 64, 64), torch.randn(1, 1, 11, 6))


def test_config_round_trip():
    cfg = ModelConfig.small(status=StatusUpdateConfig(iterations=2, sigma=(1, 1, 1, 2, 2, 2)))
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown model config keys \\['depth'\\]"):
        ModelConfig.from_dict({"depth": 3})


# ---------------------------------------------------------------- paper configuration

# The paper's layer list, written out independently of trainer.models.
PAPER_ENCODER = [(7, 64), (5, 128), (5, 256), (3, 256), (3, 512), (3, 512), (3, 512), (3, 1024), (3, 1024)]
PAPER_SKIPS = [1024, 512, 512, 256, 128]  # conv6_1 (OFF), conv5, conv4_1, conv3_1, conv2
PAPER_UPCONV = [512, 256, 128, 64]
PAPER_FUSION = [6 + 1024 * 3 * 10, 4096, 1024, 128, 32, 6]


def expected_parameters(in_channels, encoder, skips, upconv, fusion, hidden=6, layers=2) -> dict[str, int]:
    """Parameter count per network from the layer list (conv no bias + affine instance norm; FlowNetS decoder)."""
    enc, c = 0, in_channels
    for k, out in encoder:
        enc += k * k * c * out + 2 * out
        c = out
    dec, c = 9 * skips[0] * 2 + 2, skips[0]  # predict flow from the OFF
    for out, skip in zip(upconv, skips[1:], strict=False):
        dec += 16 * c * out + out  # 4x4 up-convolution
        c = skip + out + 2
        dec += 9 * c * 2 + 2  # 3x3 flow prediction
    lstm, c = 0, 12
    for _ in range(layers):
        lstm += 4 * hidden * (c + hidden) + 8 * hidden
        c = hidden
    lstm += hidden * 6 + 6  # linear head
    fc = sum(a * b + b for a, b in zip(fusion[:-1], fusion[1:], strict=True))
    return dict(cnn_flow=enc + dec, imu_net=lstm, fusion=fc)


@pytest.fixture(scope="module")
def paper_model() -> DeepVIO:
    """The paper's layers: no IMU skip path, InstanceNorm in every encoder block (our defaults differ)."""
    with torch.device("meta"):
        return DeepVIO(ModelConfig(imu_skip=False, off_norm=True))


def test_our_defaults_add_the_imu_skip_and_drop_the_off_instance_norm(paper_model):
    with torch.device("meta"):
        ours = DeepVIO(ModelConfig())
    assert count(ours.imu_net) - count(paper_model.imu_net) == 12 * 6 + 6  # the skip path
    # the two 1024-channel blocks of the OFF: affine InstanceNorm (2 x 1024) replaced by a conv bias (1024)
    assert count(paper_model.cnn_flow) - count(ours.cnn_flow) == 2 * 1024


def test_paper_off_and_first_fusion_layer(paper_model):
    with torch.device("meta"):
        _, off = paper_model.cnn_flow(torch.empty(1, 6, 192, 640))
    assert off.shape == (1, 1024, 3, 10)
    first = paper_model.fusion.first
    assert (first.in_features, first.out_features) == (30_726, 4096)
    assert count(first) == 30_726 * 4096 + 4096 == 125_857_792


def test_paper_parameter_count(paper_model):
    want = expected_parameters(6, PAPER_ENCODER, PAPER_SKIPS, PAPER_UPCONV, PAPER_FUSION)
    got = {name: count(getattr(paper_model, name)) for name in want}
    print(f"paper DeepVIO parameters: {got} total {count(paper_model):,}")
    assert got == want
    assert count(paper_model) == sum(want.values())


def test_small_parameter_count():
    model = DeepVIO(ModelConfig.small(imu_skip=False, off_norm=True))  # the paper's layers, scaled
    want = expected_parameters(
        6,
        [(k, c // 8) for k, c in PAPER_ENCODER],
        [c // 8 for c in PAPER_SKIPS],
        [c // 8 for c in PAPER_UPCONV],
        [6 + 128 * 2 * 5, 256, 64, 32, 16, 6],
    )
    print(f"small DeepVIO parameters: total {count(model):,}")
    assert {name: count(getattr(model, name)) for name in want} == want


# ---------------------------------------------------------------- status update

DT = 0.1  # s per pair


class BiasedPreintegration(nn.Module):
    """A stand-in LSTM-IMU whose output is a known function of imu - S: [omega, rho] = DT * mean(gyro, accel)."""

    def forward(self, imu, bias, hidden=None):
        c = (imu - bias[:, None]).mean(1)  # [B x 6] bias-corrected [accel, gyro]
        return DT * torch.cat([c[:, 3:], c[:, :3]], -1), hidden


class Oracle(nn.Module):
    """A stand-in FC-Fusion that returns the true motion of pair t on its t-th call."""

    def __init__(self, se3: torch.Tensor) -> None:
        super().__init__()
        self.se3, self.t = se3, 0

    def forward(self, imu_se3, off, flow=None):
        self.t += 1
        return self.se3[:, self.t - 1]


def biased_window(B=2, T=6, seed=0):
    """True IMU readings, a constant true bias, and the pair motions the bias-free readings give."""
    g = torch.Generator().manual_seed(seed)
    true = torch.randn(B, T, 11, 6, generator=g) * torch.tensor([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
    true[..., 2] += 9.81
    bias = torch.randn(B, 6, generator=g) * torch.tensor([0.3, 0.3, 0.3, 0.05, 0.05, 0.05])
    measured = true + bias[:, None, None]
    motion = torch.stack([BiasedPreintegration()(true[:, t], torch.zeros(B, 6))[0] for t in range(T)], 1)
    return measured, bias, motion


def status_model(status_update: bool, motion: torch.Tensor) -> DeepVIO:
    cfg = ModelConfig.small(
        **TINY, status_update=status_update, status=StatusUpdateConfig(iterations=3, step_size=10.0, huber_delta=10.0)
    )
    model = DeepVIO(cfg).eval()
    model.imu_net, model.fusion = BiasedPreintegration(), Oracle(motion)
    return model


def test_status_update_moves_bias_toward_truth():
    imu, bias, motion = biased_window()
    frames = torch.rand(2, 6, 6, 64, 128)
    with torch.no_grad():
        out = status_model(True, motion)(frames, imu)
    err = torch.cat([out["bias"], out["next_bias"][:, None]], 1).sub(bias[:, None]).norm(dim=-1)  # [B x T+1]
    assert torch.all(err[:, 1:] < err[:, :-1])  # closer after every pair
    assert torch.all(err[:, -1] < 0.05 * err[:, 0])


def test_vio_n_keeps_bias():
    imu, bias, motion = biased_window()
    start = torch.full((2, 6), 0.01)
    out = status_model(False, motion)(torch.rand(2, 6, 6, 64, 128), imu, bias=start)
    assert torch.equal(out["bias"], start[:, None].expand(2, 6, 6)) and torch.equal(out["next_bias"], start)


def test_update_with_real_lstm_descends_the_cost():
    torch.manual_seed(0)
    net = LSTMIMU().eval()
    imu, S, target = torch.randn(4, 11, 6), torch.zeros(4, 6), torch.randn(4, 6) * 0.3
    sigma = torch.ones(6)
    cfg = StatusUpdateConfig(iterations=1, step_size=0.1)
    S_new = update_status(lambda s: net(imu, s)[0], S, target, cfg)
    before = status_cost(net(imu, S)[0], target, sigma, cfg.huber_delta)
    after = status_cost(net(imu, S_new)[0], target, sigma, cfg.huber_delta)
    assert not S_new.requires_grad and torch.all(after < before)


def test_status_cost_is_zero_at_the_target_and_huber_beyond_delta():
    x = torch.tensor([[0.1, -0.2, 0.05, 1.0, 0.0, -0.5]])
    assert status_cost(x, x, torch.ones(6), 1.0).item() == pytest.approx(0.0, abs=1e-10)
    far, near = torch.zeros(1, 6), torch.zeros(1, 6)
    far[0, 3], near[0, 4] = 3.0, 0.5  # no rotation: e_p = rho
    assert status_cost(torch.zeros(1, 6), far, torch.ones(6), 1.0).item() == pytest.approx(2 * 3 - 1)  # Huber
    assert status_cost(torch.zeros(1, 6), near, torch.ones(6), 1.0).item() == pytest.approx(0.25)  # quadratic


def test_vo_f_runs_without_imu():
    model = DeepVIO(ModelConfig.small(**TINY, use_imu=False, status_update=False))
    out = model(torch.rand(2, 3, 6, 64, 128))
    assert out["vio_se3"].shape == (2, 3, 6)
    assert out["imu_se3"] is None and out["bias"] is None and model.imu_net is None
    c, h, w = model.config.off_shape
    assert model.fusion.first.in_features == c * h * w


def test_training_step_reaches_every_parameter():
    torch.manual_seed(0)
    model = DeepVIO(ModelConfig.small(**TINY))
    out = model(torch.rand(2, 2, 6, 64, 128), torch.randn(2, 2, 11, 6))
    loss = deepvio_loss(
        out,
        torch.randn(2, 2, 2, 64, 128),
        torch.ones(2, 2, 64, 128, dtype=torch.bool),
        torch.randn(2, 2, 6),
        torch.ones(2, 2, dtype=torch.bool),
    )
    loss["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


# ---------------------------------------------------------------- losses

H, W = 128, 256
SIZES = [(H // s, W // s) for s in (64, 32, 16, 8, 4)]


def labels(seed=0, B=2, T=3):
    """Constant flow per pair (px at H x W), random valid pixels, random se3, one invalid pair."""
    g = torch.Generator().manual_seed(seed)
    const = torch.randn(B, T, 2, 1, 1, generator=g, dtype=torch.float64) * 10
    flow = const.expand(B, T, 2, H, W).clone()
    valid = torch.rand(B, T, H, W, generator=g) < 0.8
    se3 = torch.randn(B, T, 6, generator=g, dtype=torch.float64)
    valid_pair = torch.ones(B, T, dtype=torch.bool)
    valid_pair[1, 2] = False
    return const, flow, valid, se3, valid_pair


def perfect(const, se3, offset=(0.0, 0.0)):
    """Predictions equal to the labels; flows in px of each grid, optionally off by `offset` label px."""
    off = torch.tensor(offset, dtype=torch.float64)[:, None, None]
    flows = [
        ((const + off) * torch.tensor([w / W, h / H], dtype=torch.float64)[:, None, None]).expand(
            *const.shape[:2], 2, h, w
        )
        for h, w in SIZES
    ]
    return dict(flows=flows, imu_se3=se3.clone(), vio_se3=se3.clone())


def test_losses_zero_for_perfect_predictions():
    const, flow, valid, se3, valid_pair = labels()
    terms = deepvio_loss(perfect(const, se3), flow, valid, se3, valid_pair)
    assert set(terms) == {"total", "flow", "imu", "vio", *(f"flow_{h}x{w}" for h, w in SIZES)}
    assert terms["total"].item() == pytest.approx(0.0, abs=1e-9)


def test_flow_error_is_in_label_pixels_at_every_scale():
    const, flow, valid, se3, valid_pair = labels()
    terms = deepvio_loss(perfect(const, se3, offset=(3.0, 4.0)), flow, valid, se3, valid_pair)
    for h, w in SIZES:
        assert terms[f"flow_{h}x{w}"].item() == pytest.approx(5.0, rel=1e-9)
    assert terms["flow"].item() == pytest.approx(5.0 * sum(LossConfig().flow_weights), rel=1e-9)


def test_invalid_pixels_and_pairs_are_ignored():
    const, flow, valid, se3, valid_pair = labels()
    pred = perfect(const, se3, offset=(1.0, -2.0))
    pred["vio_se3"] = pred["vio_se3"] + 0.3
    base = deepvio_loss(pred, flow, valid, se3, valid_pair)
    flow2, se32 = flow.clone(), se3.clone()
    flow2[~valid.unsqueeze(2).expand_as(flow2)] = float("nan")  # invalid pixels: anything
    flow2[1, 2] = 1e6  # the invalid pair: its flow label and its se3
    se32[1, 2] = float("nan")
    changed = deepvio_loss(pred, flow2, valid, se32, valid_pair)
    for key, value in base.items():
        assert torch.equal(value, changed[key]), key
    assert base["vio"].item() == pytest.approx(0.3 * 6, rel=1e-9)


def test_beta_scales_the_translation_term():
    se3 = torch.zeros(4, 6, dtype=torch.float64)
    ok = torch.ones(4, dtype=torch.bool)
    rot, trans = se3.clone(), se3.clone()
    rot[:, :3] += 0.1
    trans[:, 3:] += 0.1
    assert pose_loss(trans, se3, ok, beta=2.0).item() == pytest.approx(2 * pose_loss(trans, se3, ok, beta=1.0).item())
    assert pose_loss(rot, se3, ok, beta=2.0).item() == pytest.approx(pose_loss(rot, se3, ok, beta=1.0).item())
    assert pose_loss(trans, se3, ok, beta=0.5).item() == pytest.approx(0.15)


def test_pool_flow_is_valid_aware():
    flow = torch.zeros(1, 2, 4, 4)
    flow[0, 0, :2, :2] = torch.tensor([[8.0, 8.0], [8.0, 100.0]])
    valid = torch.ones(1, 4, 4, dtype=torch.bool)
    valid[0, 1, 1] = False  # the 100 is not a label
    valid[0, 2:, 2:] = torch.tensor([[True, False], [False, False]])  # 1/4 valid: below min fraction
    pooled, ok = pool_flow(flow, valid, (2, 2))
    assert pooled[0, 0, 0, 0].item() == pytest.approx(4.0)  # mean 8 px, scaled by 1/2
    assert ok.tolist() == [[[True, True], [True, False]]]


def test_flow_loss_needs_one_weight_per_scale():
    with pytest.raises(ValueError, match="5 flow weights for 2"):
        flow_loss(
            [torch.zeros(1, 2, 2, 4)] * 2,
            torch.zeros(1, 2, 8, 16),
            torch.ones(1, 8, 16, dtype=torch.bool),
            LossConfig(),
        )


def test_lstm_imu_scales_a_longer_pair_by_its_sampling_intervals():
    net = LSTMIMU(skip=True).eval()
    imu = torch.randn(2, 21, 6)  # 20 intervals: a camera frame lost between two pairs of 10
    with torch.no_grad():
        unscaled, _ = net(imu, torch.zeros(2, 6))
        nominal, _ = net(imu[:, :11], torch.zeros(2, 6))
        net.set_statistics(torch.zeros(6), torch.ones(6), torch.zeros(6), torch.ones(6), intervals=10)
        scaled, _ = net(imu, torch.zeros(2, 6))
        same, _ = net(imu[:, :11], torch.zeros(2, 6))
    torch.testing.assert_close(scaled, 2 * unscaled)
    torch.testing.assert_close(same, nominal)  # sampled as in training: exactly unchanged


def test_lstm_imu_from_before_the_duration_scaling_loads_unscaled():
    old = {k: v for k, v in LSTMIMU(skip=True).state_dict().items() if k != "intervals"}
    net = LSTMIMU(skip=True)
    net.load_state_dict(old)  # strict: only 'intervals' may be filled in
    assert float(net.intervals) == 0.0


def test_fusion_flow_feeds_one_predicted_flow_map_to_fc_fusion():
    config = ModelConfig.small(in_channels=2, fusion_flow=16)
    model = DeepVIO(config)
    c, h, w = config.off_shape
    assert config.fusion_flow_level == 2 and model.fusion.first.in_features == 6 + c * h * w + 2 * 8 * 20
    nn.init.normal_(model.fusion.layers[-1].weight)  # the residual fusion starts at zero: no gradient upstream
    frames, imu = torch.randn(2, 3, 2, 128, 320), torch.randn(2, 3, 11, 6)
    out = model(frames, imu)
    out["vio_se3"].sum().backward()  # the pose loss reaches the flow head of that level, not the finer ones
    level = model.cnn_flow.decoder.levels
    assert level[1].predict.weight.grad.abs().sum() > 0 and level[2].predict.weight.grad is None
    assert DeepVIO(ModelConfig.small(in_channels=2)).fusion.first.in_features == 6 + c * h * w  # the paper's
    with pytest.raises(ValueError, match=r"fusion_flow must be 0 or one of the predicted flows' strides \[64, 32"):
        ModelConfig.small(fusion_flow=12)


def test_bias_input_subtract_makes_s_the_bias_of_the_readings():
    net = LSTMIMU(skip=True, subtract=True).eval()
    W = torch.randn(6, 7)
    net.set_statistics(torch.randn(6), torch.rand(6) + 0.5, torch.zeros(6), torch.ones(6), preintegration=W)
    assert net.lstm.input_size == 6 and net.skip.in_features == 6
    torch.testing.assert_close(net.skip.weight, W[:, :6])
    imu, S = torch.randn(2, 11, 6), torch.randn(2, 6) * 0.1
    with torch.no_grad():
        biased, _ = net(imu + S[:, None], S)
        clean, _ = net(imu, torch.zeros(2, 6))
    torch.testing.assert_close(biased, clean)  # a reading with bias S, told S, is the clean reading
    model = DeepVIO(ModelConfig.small(in_channels=2, bias_input="subtract"))
    assert model.imu_net.lstm.input_size == 6 and DeepVIO(ModelConfig.small()).imu_net.lstm.input_size == 12
    with pytest.raises(ValueError, match="bias_input must be 'concat' or 'subtract'"):
        ModelConfig.small(bias_input="add")
