"""Inference through inductor (nets/compiled.py): the same chunks as the eager network, eager again wherever the
frozen graph would be wrong, and a clear error where it cannot be built."""

import json
import threading

import pytest
import torch

from mpdiff.cli import main
from mpdiff.errors import InputError
from mpdiff.nets import compiled
from mpdiff.policies.registry import make_policy

pytestmark = pytest.mark.skipif(compiled.compiler_missing() is not None,
                                reason=f"inductor cannot build here: {compiled.compiler_missing()}")


def _inputs(policy: torch.nn.Module) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(3)
    c = policy.config
    return torch.randn(1, c.t_obs, 16, generator=g), torch.randn(1, 4, generator=g), torch.randn(1, 4, generator=g)


def _chunk(policy: torch.nn.Module, inputs: tuple[torch.Tensor, ...], seed: int = 1) -> torch.Tensor:
    return policy.predict(*inputs, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def pair() -> tuple[torch.nn.Module, torch.nn.Module]:
    """A tiny MPD with random weights, compiled and called once, and an eager copy of it."""
    torch.manual_seed(0)
    policy, twin = make_policy("mpd", 16, 4, "tiny").eval(), make_policy("mpd", 16, 4, "tiny").eval()
    twin.load_state_dict(policy.state_dict())
    assert compiled.compile_network(policy.net)
    torch._dynamo.utils.counters.clear()
    _chunk(policy, _inputs(policy))
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] >= 2  # condition and forward were compiled
    return policy, twin


def test_a_compiled_network_samples_the_eager_chunks_to_rounding(pair: tuple) -> None:
    policy, twin = pair
    inputs = _inputs(policy)
    for seed in (1, 2):
        fast, slow = _chunk(policy, inputs, seed), _chunk(twin, inputs, seed)
        torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    with compiled.eager(policy.net):  # the eager methods are still there, bit for bit the twin's
        assert torch.equal(_chunk(policy, inputs), _chunk(twin, inputs))
    # Another batch size: a new graph (the guards are skipped only for shapes compiled before), then the old one.
    batch = tuple(torch.cat([t, 2 * t]) for t in inputs)
    torch.testing.assert_close(_chunk(policy, batch), _chunk(twin, batch), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(_chunk(policy, inputs), _chunk(twin, inputs), atol=1e-5, rtol=1e-5)


def test_threads_sharing_a_compiled_network_get_the_eager_chunks(pair: tuple) -> None:
    policy, twin = pair  # compiled for batch 1 and 2 by the test above (or here)
    inputs = _inputs(policy)
    batch = tuple(torch.cat([t, 2 * t]) for t in inputs)
    expected = {1: _chunk(twin, inputs), 2: _chunk(twin, batch)}
    with torch.no_grad():  # one more graph of `condition`: ordinary tensors outside inference mode
        policy.net(torch.zeros(1, policy.config.t_pred, 4), torch.zeros(1), inputs[0])
    errors = []

    def work() -> None:
        try:
            for _ in range(3):
                for size, args in ((1, inputs), (2, batch)):
                    torch.testing.assert_close(_chunk(policy, args), expected[size], atol=1e-5, rtol=1e-5)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(repr(e))

    threads = [threading.Thread(target=work) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_two_compiled_networks_of_one_class_keep_their_own_graphs_and_weights(pair: tuple) -> None:
    policy, twin = pair
    torch.manual_seed(7)
    other, other_twin = make_policy("mpd", 16, 4, "tiny").eval(), make_policy("mpd", 16, 4, "tiny").eval()
    other_twin.load_state_dict(other.state_dict())
    assert compiled.compile_network(other.net)
    torch._dynamo.utils.counters.clear()
    inputs = _inputs(policy)
    for _ in range(2):  # alternating: each runs the graph of its own frozen weights
        torch.testing.assert_close(_chunk(other, inputs), _chunk(other_twin, inputs), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(_chunk(policy, inputs), _chunk(twin, inputs), atol=1e-5, rtol=1e-5)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 2  # the new network's; policy's were cached


def test_training_autograd_and_changed_weights_run_the_network_eagerly(pair: tuple) -> None:
    policy, twin = pair
    inputs = _inputs(policy)
    state = inputs[0]
    c_noise, x = torch.zeros(1), torch.randn(1, policy.config.t_pred, 4)
    with torch.enable_grad():  # as in training: the eager network, so gradients reach the parameters
        out = policy.net(x, c_noise, state)
        out.sum().backward()
    assert all(p.grad is not None for p in policy.net.parameters() if p.requires_grad)
    policy.net.zero_grad(set_to_none=True)
    assert torch.equal(out.detach(), twin.net(x, c_noise, state).detach())
    # New weights, copied in place: the frozen graph holds the old ones, so the network runs eagerly again.
    torch.manual_seed(5)
    other = make_policy("mpd", 16, 4, "tiny").state_dict()
    before = _chunk(policy, inputs)
    policy.load_state_dict(other)
    twin.load_state_dict(other)
    after = _chunk(policy, inputs)
    assert not torch.allclose(before, after)
    assert torch.equal(after, _chunk(twin, inputs))


def test_a_unet_stays_eager_and_a_missing_compiler_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    unet = make_policy("dp_c", 16, 4, "tiny").net
    assert not compiled.compile_network(unet)
    assert "forward" not in vars(unet)
    monkeypatch.setattr(compiled.shutil, "which", lambda name: None)
    with pytest.raises(InputError, match="C\\+\\+ compiler"):
        compiled.compile_network(make_policy("mpd", 16, 4, "tiny").net)


def test_latency_times_the_compiled_network_beside_the_eager_one(tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "latency.json"
    assert main(["latency", "--policy", "mpd", "--preset", "tiny", "--calls", "3", "--warmup", "1",
                 "--compile", "both", "--json", str(out), "--threads", "1"]) == 0
    rows = [r for r in json.loads(out.read_text())["rows"] if r["policy"] == "mpd"]
    assert [r["compiled"] for r in rows] == [False, True]
    assert rows[0]["compile_s"] is None and rows[1]["compile_s"] > 0
    assert "mpd predict, compiled" in capsys.readouterr().out
