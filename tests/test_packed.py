"""nets/packed.py: the inference convolutions as packed matrix products equal torch's, and the policies that use
them (DP-C, MPD on the U-Net) predict what the plain torch path predicts for the same noise."""

import pytest
import torch
from torch import nn

import mpdiff
from mpdiff.nets import packed
from mpdiff.nets.conditions import batched_conditions


@pytest.fixture
def pack_everything(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(packed, "MIN_WEIGHT", 0)  # the tiny presets' weights are below the size threshold


@pytest.mark.parametrize(("kernel", "stride", "padding", "length"), [(5, 1, 2, 12), (3, 2, 1, 6), (1, 1, 0, 3),
                                                                     (3, 2, 1, 5)])
def test_packed_conv1d_equals_torch_and_tracks_weight_changes(pack_everything: None, kernel: int, stride: int,
                                                              padding: int, length: int) -> None:
    torch.manual_seed(0)
    conv = nn.Conv1d(16, 24, kernel, stride=stride, padding=padding)
    for batch in (1, 3):
        x = torch.randn(batch, 16, length)
        with torch.no_grad():
            torch.testing.assert_close(packed.conv1d(conv, x), conv(x), rtol=1e-5, atol=1e-5)
    assert "_packed_weight" in conv.__dict__  # the packed path really ran
    with torch.no_grad():
        conv.weight.mul_(-2.0)  # an optimiser step: the cached layout must be rebuilt
        torch.testing.assert_close(packed.conv1d(conv, x), conv(x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("length", [3, 6])
def test_packed_conv_transpose1d_equals_torch(pack_everything: None, length: int) -> None:
    torch.manual_seed(0)
    up = nn.ConvTranspose1d(16, 8, 4, stride=2, padding=1)  # the U-Net's upsampling
    x = torch.randn(2, 16, length)
    with torch.no_grad():
        y = packed.conv_transpose1d(up, x)
        assert y.shape == (2, 8, 2 * length)
        torch.testing.assert_close(y, up(x), rtol=1e-5, atol=1e-5)


def test_under_autograd_the_plain_path_runs_and_gradients_flow(pack_everything: None) -> None:
    conv = nn.Conv1d(4, 6, 3, padding=1)
    x = torch.randn(1, 4, 8, requires_grad=True)
    packed.conv1d(conv, x).sum().backward()
    assert x.grad is not None and conv.weight.grad is not None
    assert "_packed_weight" not in conv.__dict__
    with packed.unpacked(), torch.no_grad():
        packed.conv1d(conv, x)
    assert "_packed_weight" not in conv.__dict__  # unpacked() rules the packed path out


@pytest.mark.parametrize(("name", "overrides"), [("dp_c", {}), ("mpd", {"backbone": "unet"})])
def test_packed_predict_equals_the_plain_torch_predict_for_the_same_noise(pack_everything: None, name: str,
                                                                          overrides: dict) -> None:
    torch.manual_seed(0)
    policy = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny", overrides=overrides).eval()
    obs, pos, vel = torch.randn(2, policy.config.t_obs, 3), torch.randn(2, 2), torch.randn(2, 2)
    fast = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
    with packed.unpacked():
        plain = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    assert any("_packed_weight" in m.__dict__ for m in policy.modules())


def test_dp_c_conditions_for_all_steps_at_once_give_the_same_network_output() -> None:
    # The U-Net's condition holds every residual block's FiLM scale and bias; computed for all sampling steps in
    # one batched pass it must give the network what computing it on the spot gives.
    policy = mpdiff.make_policy("dp_c", obs_dim=3, action_dim=2, preset="tiny").eval()
    state = torch.randn(5, policy.config.t_obs * 3)
    x = torch.randn(5, policy.config.horizon, 2)
    steps = torch.tensor([90.0, 40.0, 0.0])
    batched = batched_conditions(policy.net, steps, state)
    assert len(batched[0]) == len(policy.net.blocks())  # one FiLM per residual block
    for i, step in enumerate(steps):
        torch.testing.assert_close(policy.net(x, None, None, cond=batched[i]), policy.net(x, step.expand(5), state),
                                   rtol=1e-5, atol=1e-6)
