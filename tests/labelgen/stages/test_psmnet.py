"""PSMNet backend: official layout, checkpoint round trip, malformed checkpoints, numpy matcher."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from labelgen.errors import ConfigError, ImageError
from labelgen.stages.disparity import DisparityConfig, compute_disparity
from labelgen.stages.psmnet import PSMNet, PsmnetMatcher, concat_cost_volume, load_checkpoint

MAX_DISPARITY = 48  # the smallest range the hourglasses take is 16; 48 keeps the 3D part cheap
SIZE = 256  # the smallest input: branch1 pools 64 x 64 cells of the 1/4-resolution map


def randomised(model: PSMNet, seed: int) -> PSMNet:
    """Every parameter and BatchNorm statistic drawn from a seeded distribution (He-normal convolutions,
    as in the authors' initialisation), so the output varies over the image and differs between seeds.
    """
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.Conv2d | nn.Conv3d | nn.ConvTranspose3d):
                fan_out = module.weight[0, 0].numel() * module.out_channels
                module.weight.normal_(0.0, math.sqrt(2.0 / fan_out), generator=gen)
            elif isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d):
                module.weight.uniform_(0.8, 1.2, generator=gen)
                module.bias.normal_(0.0, 0.1, generator=gen)
                module.running_mean.normal_(0.0, 0.1, generator=gen)
                module.running_var.uniform_(0.8, 1.2, generator=gen)
    return model.eval()


def official_format(model: nn.Module) -> dict:
    """What the authors' training scripts save: a DataParallel state dict plus bookkeeping."""
    return {"state_dict": {"module." + k: v for k, v in model.state_dict().items()}, "train_loss": 1.25}


@pytest.fixture(scope="module")
def trained() -> PSMNet:
    return randomised(PSMNet(MAX_DISPARITY), seed=3)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, trained) -> Path:
    path = tmp_path_factory.mktemp("psmnet") / "pretrained_model_KITTI2015.tar"
    torch.save(official_format(trained), path)
    return path


@pytest.fixture(scope="module")
def pair() -> tuple[torch.Tensor, torch.Tensor]:
    """Left and right [1 x 3 x 256 x 256] normalised-looking images, the right one seen 6 px further left."""
    scene = torch.randn(1, 3, SIZE, SIZE + 6, generator=torch.Generator().manual_seed(0))
    return scene[..., 6:], scene[..., :-6]


@pytest.fixture(scope="module")
def trained_disparity(trained, pair) -> torch.Tensor:
    """The forward pass of the saved model, computed once (it dominates the run time)."""
    with torch.no_grad():
        return trained(*pair)


def test_default_model_has_the_official_parameter_count_and_names():
    model = PSMNet()
    # The authors' Test_img.py prints "Number of model parameters: 5224768" for the stackhourglass model,
    # as quoted in third-party reports (e.g. feihuzhang/GANet issue #91); our count agrees.
    assert sum(p.numel() for p in model.parameters()) == 5_224_768
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert shapes["feature_extraction.firstconv.0.0.weight"] == (32, 3, 3, 3)
    assert shapes["feature_extraction.layer2.0.downsample.0.weight"] == (64, 32, 1, 1)
    assert shapes["feature_extraction.layer3.0.downsample.1.running_var"] == (128,)
    assert "feature_extraction.layer4.0.downsample.0.weight" not in shapes
    assert shapes["feature_extraction.branch1.1.0.weight"] == (32, 128, 1, 1)
    assert shapes["feature_extraction.lastconv.0.0.weight"] == (128, 320, 3, 3)
    assert shapes["feature_extraction.lastconv.2.weight"] == (32, 128, 1, 1)
    assert shapes["dres0.0.0.weight"] == (32, 64, 3, 3, 3)
    assert shapes["dres4.conv5.0.weight"] == (64, 64, 3, 3, 3)
    assert shapes["dres4.conv6.0.weight"] == (64, 32, 3, 3, 3)  # ConvTranspose3d: [in x out x k x k x k]
    assert shapes["classif3.2.weight"] == (1, 32, 3, 3, 3)


def test_cost_volume_pairs_left_x_with_right_x_minus_d():
    gen = torch.Generator().manual_seed(1)
    left, right = torch.randn(2, 4, 3, 10, generator=gen), torch.randn(2, 4, 3, 10, generator=gen)
    volume = concat_cost_volume(left, right, levels=5)
    assert volume.shape == (2, 8, 5, 3, 10)
    for d in range(5):
        for x in range(10):
            cell = volume[:, :, d, :, x]
            if x < d:
                assert torch.count_nonzero(cell) == 0
            else:
                assert torch.equal(cell, torch.cat([left[..., x], right[..., x - d]], dim=1))


def test_forward_gives_a_finite_disparity_per_pixel_within_the_range(trained_disparity):
    disparity = trained_disparity
    assert disparity.shape == (1, SIZE, SIZE)
    assert torch.isfinite(disparity).all()
    assert disparity.min() >= 0 and disparity.max() < MAX_DISPARITY
    assert disparity.std() > 0.1  # not the uniform-softmax constant of an untrained cost


def test_forward_rejects_inputs_the_pyramid_pooling_cannot_take(trained):
    with pytest.raises(ValueError, match="multiples of 16"):
        trained(torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 64, 128))


@pytest.mark.parametrize("max_disparity", [0, 40, -16])
def test_max_disparity_must_be_a_positive_multiple_of_16(max_disparity):
    with pytest.raises(ConfigError, match="multiple of 16"):
        PSMNet(max_disparity)


def test_official_checkpoint_round_trip(checkpoint, trained, pair, trained_disparity):
    fresh = PSMNet(MAX_DISPARITY).eval()
    assert not torch.equal(fresh.classif3[2].weight, trained.classif3[2].weight)
    report = load_checkpoint(fresh, checkpoint)
    assert report.tensors == len(trained.state_dict())
    assert report.extras == ("train_loss",)
    for (name, a), (_, b) in zip(fresh.state_dict().items(), trained.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    with torch.no_grad():
        assert torch.equal(fresh(*pair), trained_disparity)


def test_bare_state_dict_without_prefix_loads(tmp_path, trained):
    path = tmp_path / "bare.pth"
    torch.save(trained.state_dict(), path)
    assert load_checkpoint(PSMNet(MAX_DISPARITY), path).extras == ()


def _wrong_shape(state: dict) -> str:
    state["module.classif1.2.weight"] = torch.zeros(1, 32, 1, 1, 1)
    return "classif1.2.weight"


def _missing(state: dict) -> str:
    del state["module.dres3.conv4.0.1.running_mean"]
    return "dres3.conv4.0.1.running_mean"


def _unexpected(state: dict) -> str:
    state["module.dres2.classif.weight"] = torch.zeros(1)  # e.g. a different model's head
    return "dres2.classif.weight"


@pytest.mark.parametrize("corrupt", [_wrong_shape, _missing, _unexpected])
def test_checkpoint_that_does_not_fit_raises_naming_file_and_tensor(tmp_path, trained, corrupt):
    payload = official_format(trained)
    key = corrupt(payload["state_dict"])
    path = tmp_path / "other_model.tar"
    torch.save(payload, path)
    with pytest.raises(ConfigError, match="does not fit") as error:
        load_checkpoint(PSMNet(MAX_DISPARITY), path)
    assert error.value.path == path and str(path) in str(error.value) and key in str(error.value)


@pytest.mark.parametrize(
    "content, message",
    [(b"not a checkpoint", "torch.load failed"), (None, "not found")],
)
def test_unreadable_checkpoint_raises_naming_file(tmp_path, content, message):
    path = tmp_path / "weights.tar"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError, match=message) as error:
        load_checkpoint(PSMNet(MAX_DISPARITY), path)
    assert error.value.path == path


def test_checkpoint_of_non_tensors_raises(tmp_path):
    path = tmp_path / "weights.tar"
    torch.save({"state_dict": {"epoch": 3}}, path)
    with pytest.raises(ConfigError, match="state dict") as error:
        load_checkpoint(PSMNet(MAX_DISPARITY), path)
    assert error.value.path == path


def textured_pair(h: int, w: int, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint8 random texture and the same texture seen `shift` px further left."""
    texture = np.random.default_rng(4).integers(0, 256, (h, w + shift), dtype=np.uint8)
    return texture[:, shift:].copy(), texture[:, :w].copy()


def test_compute_disparity_with_psmnet_backend_at_a_size_off_the_grid(checkpoint):
    left, right = textured_pair(50, 70, shift=4)
    cfg = DisparityConfig(backend="psmnet", checkpoint=str(checkpoint), max_disparity=MAX_DISPARITY)
    disparity = compute_disparity(left, right, cfg)
    assert disparity.shape == (50, 70) and disparity.dtype == np.float32
    valid = np.isfinite(disparity)
    assert valid.any() and (disparity[valid] >= 0).all() and (disparity[valid] < MAX_DISPARITY).all()
    columns = np.broadcast_to(np.arange(70), disparity.shape)
    assert (disparity[valid] <= columns[valid]).all()  # NaN exactly where x - d < 0
    matcher = PsmnetMatcher.cached(str(checkpoint), "cpu", MAX_DISPARITY)
    assert matcher is PsmnetMatcher.cached(str(checkpoint), "cpu", MAX_DISPARITY)
    rgb = matcher(np.repeat(left[..., None], 3, axis=2), np.repeat(right[..., None], 3, axis=2))
    np.testing.assert_array_equal(rgb, disparity)  # grey is the same picture in three channels


def test_matcher_rejects_a_pair_of_different_sizes(checkpoint):
    matcher = PsmnetMatcher.cached(str(checkpoint), "cpu", MAX_DISPARITY)
    with pytest.raises(ImageError, match="differ in shape"):
        matcher(np.zeros((50, 70), np.uint8), np.zeros((50, 72), np.uint8))
    with pytest.raises(ImageError, match="uint8"):
        matcher(np.zeros((50, 70), np.float32), np.zeros((50, 70), np.float32))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_a_config_error(checkpoint):
    cfg = DisparityConfig(backend="psmnet", checkpoint=str(checkpoint), device="cuda", max_disparity=MAX_DISPARITY)
    with pytest.raises(ConfigError, match="no CUDA device"):
        compute_disparity(np.zeros((50, 70), np.uint8), np.zeros((50, 70), np.uint8), cfg)
