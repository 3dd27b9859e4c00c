"""The image encoder (ResNet-18 with GroupNorm, spatial soft-argmax keypoints) and the image preprocessing."""

import numpy as np
import pytest
import torch

from mpdiff.data.images import ImageConfig, center_crop, random_crop, resize, to_tensor
from mpdiff.nets.resnet import FrameTokens, ImageEncoder, ResNet18Trunk, SpatialSoftmax, StackedFrames


def test_the_trunk_is_resnet18_with_group_norm_and_no_batch_norm() -> None:
    trunk = ResNet18Trunk()
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in its 1000-way classifier; GroupNorm has
    # the same affine parameters as the BatchNorm it replaces
    assert sum(p.numel() for p in trunk.parameters()) == 11_689_512 - 513_000
    encoder = ImageEncoder()
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in encoder.modules())
    norms = [m for m in encoder.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert norms and all(m.num_groups == m.num_channels // 16 for m in norms)
    assert trunk(torch.zeros(2, 3, 84, 84)).shape == (2, 512, 3, 3)
    assert trunk(torch.zeros(1, 3, 224, 224)).shape == (1, 512, 7, 7)
    assert ResNet18Trunk(width=16)(torch.zeros(1, 3, 64, 64)).shape == (1, 128, 2, 2)
    assert encoder(torch.rand(2, 3, 84, 84)).shape == (2, 128)


def test_spatial_softmax_finds_a_single_peak_and_follows_a_flip() -> None:
    features = torch.full((1, 2, 5, 9), -1e4)
    features[0, 0, 1, 6] = 0.0  # row 1 of 5, column 6 of 9
    features[0, 1, 4, 0] = 0.0
    points = SpatialSoftmax()(features)
    assert points.shape == (1, 2, 2)
    torch.testing.assert_close(points[0, 0], torch.tensor([-1 + 2 * 6 / 8, -1 + 2 * 1 / 4]))  # (x along W, y)
    torch.testing.assert_close(points[0, 1], torch.tensor([-1.0, 1.0]))
    smooth = torch.randn(3, 4, 6, 7)
    flipped = SpatialSoftmax()(smooth.flip(-1))
    torch.testing.assert_close(flipped[..., 0], -SpatialSoftmax()(smooth)[..., 0])
    torch.testing.assert_close(flipped[..., 1], SpatialSoftmax()(smooth)[..., 1])


def test_frame_tokens_and_stacked_frames_shapes() -> None:
    obs = torch.randn(2, 3, 5)
    images = {"rgb": torch.rand(2, 3, 3, 64, 64), "wrist": torch.rand(2, 3, 3, 64, 64)}  # 2 x 2 maps
    tokens = FrameTokens(5, 3, ("rgb", "wrist"), features=16, width=16)
    assert tokens(obs, images).shape == (2, 3, 5 + 2 * 16) == (2, 3, tokens.out_dim)
    torch.testing.assert_close(tokens(obs, images)[..., :5], obs)  # the state passes through
    # each step on its own: changing step 0's frame leaves the other steps' tokens as they were
    other = {k: v.clone() for k, v in images.items()}
    other["rgb"][:, 0] = 0.0
    diff = (tokens(obs, other) - tokens(obs, images)).abs().amax(dim=(0, 2))
    assert diff[0] > 0 and diff[1:].max() == 0
    stacked = StackedFrames(5, 3, ("rgb",), features=16, width=16)
    assert stacked.nets["rgb"].trunk.stem[0].in_channels == 9  # 3 frames x 3 channels
    assert stacked(obs, images).shape == (2, 15 + 16) == (2, stacked.out_dim)


def test_preprocessing_scales_resizes_and_crops() -> None:
    frames = np.random.default_rng(0).integers(0, 256, (2, 4, 10, 12, 3), dtype=np.uint8)
    x = to_tensor(frames)
    assert x.shape == (2, 4, 3, 10, 12) and x.dtype == torch.float32
    torch.testing.assert_close(x[1, 2, 0], torch.from_numpy(frames[1, 2, ..., 0]).float() / 255)
    with pytest.raises(ValueError, match="uint8 RGB"):
        to_tensor(frames.astype(np.float32))
    assert resize(x, (6, 8)).shape == (2, 4, 3, 6, 8)
    constant = torch.full((1, 3, 20, 20), 0.25)
    torch.testing.assert_close(resize(constant, (7, 7)), torch.full((1, 3, 7, 7), 0.25))
    crops = random_crop(x, (8, 9), torch.Generator().manual_seed(0))
    assert crops.shape == (2, 4, 3, 8, 9)
    for b in range(2):  # the same window of every frame of a sample
        hits = [(t, s) for t in range(3) for s in range(4) if torch.equal(crops[b], x[b, ..., t:t + 8, s:s + 9])]
        assert len(hits) == 1
    torch.testing.assert_close(center_crop(x, (8, 10)), x[..., 1:9, 1:11])
    with pytest.raises(ValueError, match="fit inside"):
        ImageConfig(resize=(84, 84), crop=(96, 96))


@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t", "dp_c"])
def test_every_policy_trains_and_predicts_on_frames_and_state(name: str) -> None:
    import mpdiff

    images = {"keys": ("rgb",), "resize": (72, 72), "crop": (64, 64), "features": 16, "width": 16}
    policy = mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny", overrides={"images": images})
    c = policy.config
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (4, c.t_obs, 3, 72, 72), dtype=torch.uint8, generator=g)
    batch = {"obs": torch.randn(4, c.t_obs, 2, generator=g), "action": torch.randn(4, c.window, 2, generator=g),
             "init_pos": torch.zeros(4, 2), "init_vel": torch.zeros(4, 2), "images": {"rgb": frames}}
    loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    loss.backward()
    trunk = policy.encoder.nets["rgb"].trunk
    assert trunk.stem[0].weight.grad.abs().sum() > 0  # the camera's network learns with the policy
    args = batch["obs"], batch["init_pos"], batch["init_vel"]
    a = policy.predict(*args, images={"rgb": frames}, generator=torch.Generator().manual_seed(2))
    assert a.shape == (4, c.t_pred, 2)
    b = policy.predict(*args, images={"rgb": frames.float() / 255}, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(a, b)  # uint8 and [0, 1] floats are the same frames
    with pytest.raises(ValueError, match="missing camera"):
        policy.predict(*args)
    with pytest.raises(ValueError, match=r"images\['rgb'\] must have shape \(B, t_obs=\d, 3, H=72, W=72\)"):
        policy.predict(*args, images={"rgb": frames[..., :64, :64]})


@pytest.mark.long
def test_demos_with_images_train_and_evaluate_a_camera_policy_through_the_cli(tmp_path, capsys) -> None:
    import json

    from mpdiff.cli import main

    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["demos", "--task", "btm", "--num", "2", "--images", "--out", str(data), "--workers", "1",
                 "--no-progress"]) == 0
    frames = np.load(data / "demo_0000" / "rgb.npz")["arr_0"]
    capsys.readouterr()
    assert main(["info", str(data)]) == 0
    text = capsys.readouterr().out
    assert "cameras rgb (train --obs rgb)" in text  # the description names the camera
    assert "camera rgb: frames of 256 x 256 x 3" in text and "\nrgb " not in text  # not summed up as an array
    assert frames.dtype == np.uint8 and frames.shape[1:] == (256, 256, 3) and frames.std() > 1
    assert main(["train", "--data", str(data), "--task", "btm", "--obs", "rgb", "--policy", "mpd", "--preset",
                 "tiny", "--steps", "3", "--out", str(run), "--no-progress", "--train.val_every=3"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["dataset"]["image_keys"] == ["rgb"] and config["dataset"]["obs_keys"] == []
    assert config["policy"]["images"]["keys"] == ["rgb"] and config["policy"]["obs_dim"] == 0
    out = tmp_path / "eval.json"
    assert main(["eval", str(run), "--task", "btm", "--episodes", "1", "--workers", "1", "--no-progress",
                 "--latency-calls", "3", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["episodes"] == 1 and not result["failed_episodes"] and result["latency_ms"]["median_ms"] > 0


def _camera_data(root, frames: list) -> None:
    """Two demonstrations of 20 steps with an `rgb` key given as `frames` (one entry per demonstration)."""
    import yaml

    for i, rgb in enumerate(frames):
        demo = root / f"demo_{i}"
        demo.mkdir(parents=True)
        np.savez(demo / "action.npz", np.random.default_rng(i).normal(size=(20, 2)))
        np.savez(demo / "pos.npz", np.random.default_rng(i).normal(size=(20, 2)))
        if isinstance(rgb, np.ndarray):
            np.savez(demo / "rgb.npz", rgb)
        else:
            rgb(demo)
    (root / "dataset.yaml").write_text(yaml.safe_dump({"obs_keys": ["pos"], "image_keys": ["rgb"]}))


@pytest.mark.parametrize("case", ["channels", "dtype", "sizes", "missing", "corrupt png"])
def test_bad_frames_exit_2_with_one_line_naming_the_file(case: str, tmp_path, capsys) -> None:
    from PIL import Image

    from mpdiff.cli import main

    good = np.zeros((20, 32, 32, 3), np.uint8)
    bad, needle = {
        "channels": (np.zeros((20, 32, 32, 4), np.uint8), "rgb.npz"),
        "dtype": (np.zeros((20, 32, 32, 3), np.float32), "rgb.npz"),
        "sizes": (lambda d: [Image.fromarray(np.zeros((32 + (k == 5), 32, 3), np.uint8)).save(d / "rgb" / f"{k}.png")
                             for k in [(d / "rgb").mkdir()] and range(20)], "5.png"),
        "missing": (lambda d: None, "missing image key 'rgb'"),
        "corrupt png": (lambda d: [(d / "rgb").mkdir(), *[Image.fromarray(good[0]).save(d / "rgb" / f"{k}.png")
                                                          for k in range(20)], (d / "rgb" / "7.png").write_bytes(b"x")],
                        "7.png"),
    }[case]
    _camera_data(tmp_path / "data", [good, bad])
    capsys.readouterr()
    code = main(["train", "--data", str(tmp_path / "data"), "--obs", "rgb+state", "--policy", "mpd", "--preset",
                 "tiny", "--steps", "1", "--out", str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0] and "demo_1" in err[0], err
