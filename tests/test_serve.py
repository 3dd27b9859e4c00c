"""`mpdiff serve` on loopback: a client at 1 kHz, and malformed requests that each get an error reply while a
well-behaved client keeps being served."""

import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from test_deploy import OFFSET, SCALE, agent

import mpdiff
from mpdiff.agent import Agent
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.deploy import Client, PlanClient, Server


def serving(name: str, **kwargs):  # noqa: ANN201
    srv = Server(agent(name), "tcp://127.0.0.1:*", **kwargs)  # a free port
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    thread.start()
    return srv, thread


@pytest.fixture
def server():
    srv, thread = serving("mpd")
    yield srv
    srv.close()
    thread.join(timeout=5)


@pytest.mark.parametrize("name, ensemble_m", [("mpd", None), ("dp_t", 0.5)])
def test_a_plan_client_decodes_the_same_stream_as_the_servers_controller(name: str, ensemble_m) -> None:  # noqa: ANN001
    srv, thread = serving(name, ensemble_m=ensemble_m)
    client = PlanClient(srv.address, poll_s=0.002)
    client.start(OFFSET)
    assert abs(client.offset) < 0.05  # one clock on loopback
    handle = srv.handle  # from here the server takes 0.5 s to answer a plan poll: a setpoint must not wait for it
    srv.handle = lambda c, p: (time.sleep(0.5) if msgpack.unpackb(p).get("op") == "plans" else None, handle(c, p))[1]
    start, k, worst = time.monotonic(), 0, 0.0
    while time.monotonic() - start < 1.5 or (joined(srv) < 2 and time.monotonic() - start < 20):  # slow machines
        if k % 100 == 0:
            client.observe({"pos": np.array([np.sin(k / 1000), 0.0])})
        began = time.perf_counter()
        pos, vel = client.setpoint()
        worst = max(worst, time.perf_counter() - began) if time.monotonic() - start > 0.1 else worst  # after a warm-up
        assert pos.shape == (2,) and np.isfinite(vel).all()
        k += 1
        time.sleep(max(0.0, start + k * 1e-3 - time.monotonic()))
    (ctrl,) = srv.controllers.values()
    ctrl.stop()  # no new plans from here: the client catches up with the server's last
    while client.seq < ctrl.recent[-1].seq:
        client.setpoint()
        time.sleep(0.002)
    t0 = client.now()
    for t in t0 + np.linspace(0.0, 1.0, 101):  # the rest of the stream, on both sides, joins included
        np.testing.assert_allclose(client.setpoint(t), ctrl.setpoint(t), rtol=0, atol=1e-12)
    joins = client.stream.joins
    client.close()
    srv.close()
    thread.join(timeout=5)
    assert len(joins) >= 2 and client.seq >= 2
    if name == "mpd":  # C1 at every join, normalised units, as the in-process controller
        assert all(j.pos_jump / SCALE.min() < 1e-6 and j.vel_jump / SCALE.min() < 1e-4 for j in joins)
    # A setpoint never waits for the server's 0.5 s; half of it leaves room for a loaded machine's scheduler, which
    # stalled this loop for up to 0.11 s with four processes on 2 cores.
    assert worst < 0.25


def joined(srv: Server) -> int:
    """Joins so far of the one client's controller on the server (in this process)."""
    return sum(len(c.joins) for c in list(srv.controllers.values()))


def test_a_client_at_1khz_is_served_without_a_crash(server) -> None:
    client = Client(server.address)
    assert client.start(OFFSET)["action_dim"] == 2
    start, k = time.monotonic(), 0
    while time.monotonic() - start < 1.5 or (joined(server) < 2 and time.monotonic() - start < 20):  # slow machines
        if k % 100 == 0:
            client.observe({"pos": np.zeros(2)})
        pos, vel = client.setpoint()
        assert pos.shape == (2,) and np.isfinite(vel).all()
        k += 1
        time.sleep(max(0.0, start + k * 1e-3 - time.monotonic()))
    stats = client.stats()
    report = client.latency_report()
    client.close()
    assert k > 500 and stats["joins"] >= 2
    assert report["median_ms"] < 5  # a setpoint is answered from the current plan, not after planning


BAD = [
    b"\xc1",  # not msgpack (a reserved byte)
    b"\x92\x01",  # truncated
    msgpack.packb([1, 2]),  # not a map
    msgpack.packb({"pos": [1.0, 2.0]}),  # no op
    msgpack.packb({"op": 3}),  # op not a string
    msgpack.packb({"op": "fly"}),  # unknown op
    msgpack.packb({"op": "start"}),  # missing pos
    msgpack.packb({"op": "start", "pos": [1.0, 2.0], "x": 1}),  # extra key
    msgpack.packb({"op": "start", "pos": [1.0]}),  # wrong width
    msgpack.packb({"op": "start", "pos": "12"}),  # not a list
    msgpack.packb({"op": "start", "pos": [1.0, "a"]}),  # not numbers
    msgpack.packb({"op": "start", "pos": [float("nan"), 1.0]}),  # NaN
    msgpack.packb({"op": "start", "pos": [True, False]}),  # booleans are not numbers
    msgpack.packb({"op": "start", "pos": [[1.0], [2.0]]}),  # nested
    msgpack.packb({"op": "observe", "obs": {"pos": [0.0, 0.0]}}),  # before start (a fresh client)
    msgpack.packb({"op": "setpoint", "t": 1.0}),  # extra key
    msgpack.packb({"op": "observe", "obs": [0.0, 0.0]}),  # obs not a map
    msgpack.packb({"op": "observe", "obs": {"velocity": [0.0, 0.0]}}),  # wrong key
    msgpack.packb({"op": "observe", "obs": {"pos": [0.0, float("inf")]}}),  # inf
    b"\x00" * (5 << 20),  # oversized
    msgpack.packb({"op": "plans"}),  # missing after
    msgpack.packb({"op": "plans", "after": -1.5}),  # not a plan number
]


def test_malformed_requests_get_an_error_reply_and_the_server_keeps_serving(server) -> None:
    good = Client(server.address)
    good.start(OFFSET)
    good.observe({"pos": np.zeros(2)})
    for i, payload in enumerate(BAD):
        bad = Client(server.address)  # a fresh client per request: the 'before start' case needs one
        reply = bad.request(payload)
        bad.close()
        assert reply["ok"] is False and reply["error"], (i, reply)
        pos, _ = good.setpoint()  # the well-behaved client is still served
        assert np.isfinite(pos).all()
    assert server.errors == len(BAD) == 22
    good.close()


def test_a_plan_client_raises_when_the_server_stops_answering() -> None:
    srv, thread = serving("mpd")
    client = PlanClient(srv.address, poll_s=0.002, timeout_s=0.3)
    client.start(OFFSET)
    srv.close()
    thread.join(timeout=5)
    start = time.monotonic()
    with pytest.raises(TimeoutError, match="no reply"):
        while time.monotonic() - start < 5:
            pos, _ = client.setpoint()  # meanwhile it holds its start position
            np.testing.assert_allclose(pos, OFFSET)
            time.sleep(0.001)
    assert time.monotonic() - start < 2
    client.close()  # its stop request times out too; the socket is closed all the same


def camera_agent() -> Agent:
    torch.manual_seed(0)
    images = {"keys": ("rgb",), "resize": (36, 36), "crop": (32, 32), "features": 8, "width": 16}
    policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny", overrides={"t_act": 6, "images": images})
    norm = Normalizer("minmax", {"pos": np.zeros(2), "action": OFFSET}, {"pos": np.ones(2), "action": SCALE})
    return Agent(policy, norm, DatasetSpec(dt=0.1, obs_keys=("pos",), image_keys=("rgb",)))


def test_a_camera_policy_is_served_with_its_frames_and_bad_frames_get_error_replies() -> None:
    srv = Server(camera_agent(), "tcp://127.0.0.1:*")
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    thread.start()
    client = Client(srv.address)
    assert client.start(OFFSET)["cameras"] == ["rgb"]
    rng = np.random.default_rng(0)
    start = time.monotonic()
    while joined(srv) < 2 and time.monotonic() - start < 30:  # frames at any size: resized as in training
        client.observe({"pos": rng.normal(size=2)}, {"rgb": rng.integers(0, 256, (48, 40, 3), dtype=np.uint8)})
        pos, vel = client.setpoint()
        assert np.isfinite(pos).all() and np.isfinite(vel).all()
        time.sleep(0.1)
    assert joined(srv) >= 2  # the planner took the frames and planned
    frame = {"shape": [4, 4, 3], "data": bytes(48)}
    bad = [{"op": "observe", "obs": {"pos": [0.0, 0.0]}},  # no frames
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"depth": frame}},  # another camera
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"rgb": {"shape": [4, 4, 3], "data": bytes(47)}}},
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"rgb": {"shape": [4, 4], "data": bytes(16)}}},
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"rgb": {"shape": [4, 4, 3], "data": [0] * 48}}},
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"rgb": {"shape": [0, 4, 3], "data": b""}}},
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"rgb": bytes(48)}},
           {"op": "observe", "obs": {"pos": [0.0, 0.0]}, "frames": {"rgb": frame}}]  # not the earlier frames' size
    for request in bad:
        reply = client.request(msgpack.packb(request))
        assert reply["ok"] is False and "frames" in reply["error"], (request, reply)
    client.observe({"pos": np.zeros(2)}, {"rgb": np.zeros((48, 40, 3), np.uint8)})  # still served
    assert np.isfinite(client.setpoint()[0]).all()
    assert srv.errors == len(bad)
    client.close()
    srv.close()
    thread.join(timeout=5)
