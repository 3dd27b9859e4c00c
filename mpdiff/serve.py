"""`mpdiff serve RUN --port P`: a trained agent behind a ZeroMQ socket, observations in, setpoints (or plans) out.

Each client (a robot's control loop) gets its own `mpdiff.deploy.Controller` with a planning thread. Requests and
replies are msgpack maps; every reply has "ok" (and "error" when false):

    {"op": "start", "pos": [D floats]}           -> {"ok", "action_dim", "obs": {key: width}, "cameras": [key, ...],
                                                     "rate_hz", "dt", "t", "prodmp", "offset", "scale", "ensemble_m"}
    {"op": "observe", "obs": {key: [floats]}}    -> {"ok"}          once per control step, the task's keys
    {"op": "observe", "obs": {...}, "frames": {camera: {"shape": [H, W, 3], "data": bytes}}}
                                                 -> {"ok"}          a camera policy's step: its frames, uint8 RGB,
                                                                    row-major bytes, any size (resized as in
                                                                    training) but the same for a client's session
    {"op": "setpoint"}                           -> {"ok", "pos": [D], "vel": [D], "t"}
    {"op": "plans", "after": n}                  -> {"ok", "plans": [plan, ...], "t"}   the plans numbered above n
    {"op": "stats"}                              -> {"ok", "misses", "joins", "latency_ms"}
    {"op": "stop"}                               -> {"ok"}          ends this client's controller

Times ("t", a plan's "t0") are seconds on the server's monotonic clock. A client at 1 kHz should not ask for every
setpoint (a round trip per tick: 9 % of ticks missed on BTM, docs/experiments/deployment.md) but for the plans,
and decode them itself: `PlanClient` does, with the same `Stream` as the server's controller. A plan is
{"seq", "t0", "origin", "late", "kind": "prodmp", "z": [D (N + 3)]} (MPD: per DoF the ProDMP's weights, goal and
start state, normalised, row-major, with time 0 at "origin"; decoded with `ProDMP(**prodmp)` and the action's offset
and scale) or {"seq", "t0", "origin", "late", "kind": "linear", "dt", "pos": [D], "chunk": [K D]} (a baseline's
chunk, action k due at origin + (k + 1) dt, followed from the commanded "pos" at t0; raw units, row-major).
"t0" is when the plan takes over (see mpdiff.deploy).

A malformed request (not msgpack, not a map, unknown op, missing or extra keys, wrong widths, non-numbers, NaN,
frames whose bytes do not match their shape, over `max_bytes`) gets {"ok": false, "error": "..."} and a line in
the log; the server never stops for it, and one ROUTER socket serves the clients in turn, so none blocks another.
Loopback only unless --host says otherwise. Needs the `serve` extra (pyzmq, msgpack).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from mpdiff.agent import Agent
from mpdiff.errors import InputError

log = logging.getLogger("mpdiff.serve")
MAX_BYTES = 1 << 22  # the largest request accepted (4 MiB): a camera frame of 256 x 256 x 3 is 192 KiB, of
# 640 x 480 x 3 900 KiB
MAX_SIDE = 4096  # pixels: the largest frame height or width accepted


def _modules():  # noqa: ANN202
    try:
        import msgpack
        import zmq
    except ImportError as e:
        raise InputError("mpdiff serve: pyzmq and msgpack are not installed; pip install 'mpdiff[serve]'") from e
    return zmq, msgpack


class BadRequest(Exception):
    """A request the server answers with an error."""


def _floats(value: Any, width: int, what: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                       for v in value):
        raise BadRequest(f"{what}: expected a list of {width} numbers")
    array = np.asarray(value, np.float64)
    if array.shape != (width,):
        raise BadRequest(f"{what}: expected {width} numbers, got {array.size}")
    if not np.isfinite(array).all():
        raise BadRequest(f"{what}: NaN or inf")
    return array


def _frame(value: Any, what: str) -> np.ndarray:
    """{"shape": [H, W, 3], "data": H W 3 bytes} -> a uint8 (H, W, 3) frame."""
    if not isinstance(value, dict) or set(value) != {"shape", "data"}:
        raise BadRequest(f'{what}: expected a map {{"shape": [H, W, 3], "data": bytes}}')
    shape, data = value["shape"], value["data"]
    if (not isinstance(shape, (list, tuple)) or len(shape) != 3 or shape[2] != 3
            or not all(isinstance(n, int) and not isinstance(n, bool) and 0 < n <= MAX_SIDE for n in shape)):
        raise BadRequest(f"{what}: shape must be [H, W, 3] with 0 < H, W <= {MAX_SIDE}, got {shape!r}")
    if not isinstance(data, bytes):
        raise BadRequest(f"{what}: data must be bytes (msgpack bin), got {type(data).__name__}")
    if len(data) != shape[0] * shape[1] * 3:
        raise BadRequest(f"{what}: {len(data)} bytes for a frame of shape {shape} ({shape[0] * shape[1] * 3})")
    return np.frombuffer(data, np.uint8).reshape(shape)


def frame_message(frame) -> dict:  # noqa: ANN001
    """A uint8 (H, W, 3) frame as an "observe" request carries it."""
    frame = np.ascontiguousarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"a frame must be uint8 (H, W, 3), got {frame.dtype} {frame.shape}")
    return {"shape": list(frame.shape), "data": frame.tobytes()}


class Server:
    """The request loop of `mpdiff serve`; `serve_forever` until `close`."""

    def __init__(self, agent: Agent, address: str, *, rate_hz: float = 1000.0, max_bytes: int = MAX_BYTES,
                 ensemble_m: float | None = None) -> None:
        zmq, self.msgpack = _modules()
        self.agent, self.rate_hz, self.max_bytes, self.ensemble_m = agent, rate_hz, max_bytes, ensemble_m
        self.obs_widths = {k: int(agent.normalizer.offset[k].size) for k in agent.spec.stored_keys
                           if k != agent.spec.action_key}
        self.cameras = tuple(agent.spec.image_keys)
        self.action_dim = int(agent.normalizer.offset[agent.spec.action_key].size)
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.bind(address)
        self.address = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.controllers: dict[bytes, Any] = {}
        self._running, self.errors = True, 0
        self._serving = threading.Event()

    def handle(self, client: bytes, payload: bytes) -> dict:
        """The reply to one request (errors included)."""
        try:
            if len(payload) > self.max_bytes:
                raise BadRequest(f"request of {len(payload)} bytes, more than {self.max_bytes}")
            try:
                request = self.msgpack.unpackb(payload, raw=False, strict_map_key=True)
            except Exception as e:  # noqa: BLE001 (msgpack raises several types for garbage)
                raise BadRequest(f"not msgpack ({type(e).__name__})") from e
            if not isinstance(request, dict) or not isinstance(request.get("op"), str):
                raise BadRequest('expected a map with a string "op"')
            return self._dispatch(client, request)
        except BadRequest as e:
            self.errors += 1
            log.warning("client %s: bad request: %s", client.hex(), e)
            return {"ok": False, "error": str(e)}

    def _dispatch(self, client: bytes, request: dict) -> dict:
        from mpdiff.deploy import Controller

        op = request["op"]
        allowed = {"start": {"op", "pos"}, "observe": {"op", "obs", "frames"} if self.cameras else {"op", "obs"},
                   "setpoint": {"op"}, "plans": {"op", "after"}, "stats": {"op"}, "stop": {"op"}}
        if op not in allowed:
            raise BadRequest(f"unknown op {op!r}; one of {', '.join(allowed)}")
        if set(request) != allowed[op]:
            raise BadRequest(f"{op}: expected the keys {sorted(allowed[op])}, got {sorted(request)}")
        if op == "start":
            self._stop(client)
            ctrl = Controller(self.agent, _floats(request["pos"], self.action_dim, "pos"), rate_hz=self.rate_hz,
                              ensemble_m=self.ensemble_m)
            self.controllers[client] = ctrl
            key, policy = self.agent.spec.action_key, self.agent.policy
            prodmp = policy.prodmp.settings if hasattr(policy, "prodmp") else None
            return {"ok": True, "action_dim": self.action_dim, "obs": self.obs_widths, "cameras": list(self.cameras),
                    "rate_hz": self.rate_hz,
                    "dt": policy.config.dt, "t": ctrl.clock(), "prodmp": prodmp, "ensemble_m": self.ensemble_m,
                    "offset": self.agent.normalizer.offset[key].tolist(),
                    "scale": self.agent.normalizer.scale[key].tolist()}
        ctrl = self.controllers.get(client)
        if ctrl is None:
            raise BadRequest(f'{op}: send {{"op": "start", "pos": [...]}} first')
        if op == "observe":
            obs = request["obs"]
            if not isinstance(obs, dict) or set(obs) != set(self.obs_widths):
                got = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
                raise BadRequest(f"observe: obs must hold the keys {sorted(self.obs_widths)}, got {got}")
            row = {k: _floats(v, self.obs_widths[k], f"obs[{k!r}]") for k, v in obs.items()}
            if self.cameras:
                frames = request["frames"]
                if not isinstance(frames, dict) or set(frames) != set(self.cameras):
                    got = sorted(frames) if isinstance(frames, dict) else type(frames).__name__
                    raise BadRequest(f"observe: frames must hold the cameras {sorted(self.cameras)}, got {got}")
                row.update({k: _frame(v, f"frames[{k!r}]") for k, v in frames.items()})
            try:
                ctrl.observe(row)
            except ValueError as e:  # a camera's frames changed size within the session
                raise BadRequest(f"frames: {e}") from e
            if ctrl._thread is None:  # plan once there is a history
                ctrl.start()
            return {"ok": True}
        if op == "setpoint":
            t = ctrl.clock()
            pos, vel = ctrl.setpoint(t)
            return {"ok": True, "pos": pos.tolist(), "vel": vel.tolist(), "t": t}
        if op == "plans":
            after = request["after"]
            if not isinstance(after, int) or isinstance(after, bool) or after < 0:
                raise BadRequest("plans: after must be a plan number >= 0")
            return {"ok": True, "plans": [plan_message(p) for p in ctrl.plans_after(after)], "t": ctrl.clock()}
        if op == "stats":
            return {"ok": True, "misses": ctrl.misses, "joins": len(ctrl.joins), "latency_ms": 1000 * ctrl.latency_s}
        self._stop(client)
        return {"ok": True}

    def _stop(self, client: bytes) -> None:
        ctrl = self.controllers.pop(client, None)
        if ctrl is not None:
            ctrl.stop()

    def serve_forever(self, poll_ms: int = 100) -> None:
        """Answer requests until `close` (from any thread); the socket is closed here, by its own thread."""
        self._serving.set()
        try:
            while self._running:
                if not self.socket.poll(poll_ms):
                    continue
                frames = self.socket.recv_multipart(copy=True)
                client, payload = frames[0], frames[-1]
                reply = self.handle(client, payload) if len(frames) >= 2 else {"ok": False, "error": "empty request"}
                self.socket.send_multipart([client, b"", self.msgpack.packb(reply)] if len(frames) == 3 else
                                           [client, self.msgpack.packb(reply)])
        finally:
            self._cleanup()
            self._serving.clear()

    def close(self) -> None:
        self._running = False
        if not self._serving.is_set():
            self._cleanup()

    def _cleanup(self) -> None:
        for client in list(self.controllers):
            self._stop(client)
        if not self.socket.closed:
            self.socket.close()
            self.context.term()


def _report(round_trips: list[float]) -> dict:
    """Round trips (s) -> their count and median, p95 and max in ms."""
    ms = 1000 * np.asarray(round_trips)
    return {"requests": int(ms.size), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "max_ms": float(ms.max())}


def plan_message(plan) -> dict:  # noqa: ANN001
    """A Controller's plan as the "plans" reply carries it (see the module's docstring)."""
    from mpdiff.deploy import LinearPlan, ProDMPPlan

    head = {"seq": plan.seq, "t0": plan.t0, "origin": plan.origin, "late": bool(plan.late)}
    if isinstance(plan, ProDMPPlan):
        return {**head, "kind": "prodmp", "z": plan.z.ravel().tolist()}
    if isinstance(plan, LinearPlan):
        return {**head, "kind": "linear", "dt": plan.dt, "pos": plan.knots[0].tolist(),
                "chunk": plan.chunk.ravel().tolist()}
    raise TypeError(f"no message for a {type(plan).__name__}")


def plan_from_message(message: dict, prodmp, offset: np.ndarray, scale: np.ndarray):  # noqa: ANN001, ANN201
    """The plan that `plan_message` described; `prodmp` decodes MPD's (None for the baselines)."""
    from mpdiff.deploy import LinearPlan, ProDMPPlan

    if message["kind"] == "prodmp":
        plan = ProDMPPlan(prodmp, np.asarray(message["z"]), message["t0"], message["origin"], offset, scale)
    else:
        chunk = np.asarray(message["chunk"], np.float64).reshape(-1, len(offset))
        plan = LinearPlan(chunk, message["t0"], message["dt"], np.asarray(message["pos"]), message["origin"])
    plan.seq, plan.late = message["seq"], message["late"]
    return plan


def observe_message(obs: dict, frames: dict | None = None) -> dict:
    """The "observe" request of one control step."""
    message = {"op": "observe", "obs": {k: [float(v) for v in np.ravel(x)] for k, x in obs.items()}}
    if frames is not None:
        message["frames"] = {k: frame_message(f) for k, f in frames.items()}
    return message


class Client:
    """A control loop's side of `mpdiff serve`: start(pos), observe(obs), setpoint() -> (pos, vel), stats().
    Raises RuntimeError with the server's message for an error reply; keeps every round-trip time (s)."""

    def __init__(self, address: str, timeout_s: float = 5.0) -> None:
        zmq, self.msgpack = _modules()
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REQ)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.RCVTIMEO, int(1000 * timeout_s))
        self.socket.connect(address)
        self.round_trips: list[float] = []

    def request(self, message: dict | bytes) -> dict:
        start = time.perf_counter()
        self.socket.send(message if isinstance(message, bytes) else self.msgpack.packb(message))
        reply = self.msgpack.unpackb(self.socket.recv(), raw=False)
        self.round_trips.append(time.perf_counter() - start)
        return reply

    def _ok(self, message: dict) -> dict:
        reply = self.request(message)
        if not reply.get("ok"):
            raise RuntimeError(reply.get("error"))
        return reply

    def start(self, pos) -> dict:  # noqa: ANN001
        return self._ok({"op": "start", "pos": [float(v) for v in np.ravel(pos)]})

    def observe(self, obs: dict, frames: dict | None = None) -> None:
        """One control step's observation (the task's keys) and, for a camera policy, its frames {camera: uint8
        (H, W, 3)}."""
        self._ok(observe_message(obs, frames))

    def setpoint(self) -> tuple[np.ndarray, np.ndarray]:
        reply = self._ok({"op": "setpoint"})
        return np.asarray(reply["pos"]), np.asarray(reply["vel"])

    def stats(self) -> dict:
        return self._ok({"op": "stats"})

    def latency_report(self) -> dict:
        """Round-trip times of the requests so far: median, p95 and max in ms."""
        return _report(self.round_trips)

    def close(self) -> None:
        self.socket.close()
        self.context.term()


class PlanClient:
    """A 1 kHz loop's side of `mpdiff serve` that receives the plans, not the setpoints: the server's controller
    plans, this client keeps the same `mpdiff.deploy.Stream` of its plans and decodes setpoints itself (an MPD
    setpoint through the ProDMP's basis table: tens of microseconds). `setpoint()` never waits on the socket: it
    handles whatever replies have come, asks for new plans every `poll_s`, and answers from the plans it has.
    `observe(obs)` sends without waiting. Times are the server's clock, estimated at `start` from the quickest of
    five round trips (`offset`, s, added to this machine's monotonic clock; on loopback it is about zero).

        client = PlanClient("tcp://127.0.0.1:5555")
        client.start(pos)
        every 1 ms:     pos, vel = client.setpoint()
        every dt:       client.observe(obs)

    An error reply raises RuntimeError with the server's message, at the call that receives it; a request
    unanswered for timeout_s raises TimeoutError (the stream would otherwise hold its last plan for ever)."""

    def __init__(self, address: str, *, poll_s: float = 0.005, timeout_s: float = 5.0) -> None:
        zmq, self.msgpack = _modules()
        self.zmq, self.poll_s, self.timeout_s = zmq, poll_s, timeout_s
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.DEALER)  # requests go out without waiting for the replies
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(address)
        self.waiting: list[tuple[str, float]] = []  # (op, time sent) of the requests not answered yet, in order
        self.last_reply: dict = {}
        self.seq, self.offset, self.last_poll = 0, 0.0, float("-inf")
        self.stream = self.prodmp = self.action_offset = self.action_scale = None
        self.poll_round_trips: list[float] = []  # s, from sending a plans request to handling its reply

    def _send(self, message: dict) -> None:
        self.socket.send(self.msgpack.packb(message))
        self.waiting.append((message["op"], time.monotonic()))

    def _receive(self, block: bool) -> bool:
        """Handle one reply (waiting up to timeout_s when `block`); False when none has come."""
        if block and not self.socket.poll(int(1000 * self.timeout_s)):
            raise TimeoutError(f"no reply from the server in {self.timeout_s:g} s")
        try:
            payload = self.socket.recv(flags=0 if block else self.zmq.NOBLOCK)
        except self.zmq.Again:
            return False
        reply = self.msgpack.unpackb(payload, raw=False)
        op, sent = self.waiting.pop(0)
        if not reply.get("ok"):
            raise RuntimeError(f"{op}: {reply.get('error')}")
        if op == "plans":
            self.poll_round_trips.append(time.monotonic() - sent)
            for message in reply["plans"]:
                if message["seq"] > self.seq:
                    self.stream.add(plan_from_message(message, self.prodmp, self.action_offset, self.action_scale))
                    self.seq = message["seq"]
        self.last_reply = reply
        return True

    def _call(self, message: dict) -> dict:
        """Send and wait for the reply (handling the replies before it)."""
        self._send(message)
        while self.waiting:
            self._receive(block=True)
        return self.last_reply

    def start(self, pos) -> dict:  # noqa: ANN001
        """Begin at the raw position `pos` (D,); returns the server's start reply."""
        from mpdiff.deploy import Stream
        from mpdiff.prodmp import ProDMP

        pos = np.asarray(pos, np.float64).ravel()
        reply = self._call({"op": "start", "pos": pos.tolist()})
        self.action_offset, self.action_scale = np.asarray(reply["offset"]), np.asarray(reply["scale"])
        self.prodmp = ProDMP(**reply["prodmp"]) if reply["prodmp"] is not None else None
        if self.prodmp is not None:
            self.prodmp.table()  # built here, not in the first tick
        self.stream, self.seq, self.last_poll = Stream(pos, reply["ensemble_m"]), 0, float("-inf")
        # The server's clock: its time in the quickest of a few round trips, taken as their midpoint (NTP's way).
        trips = []
        for _ in range(5):
            sent = time.monotonic()
            t = self._call({"op": "plans", "after": 0})["t"]
            received = time.monotonic()
            trips.append((received - sent, t - (sent + received) / 2))
        self.offset = min(trips)[1]
        return reply

    def observe(self, obs: dict, frames: dict | None = None) -> None:
        """Send one control step's observation (the task's keys; a camera policy's frames {camera: uint8 (H, W,
        3)}) without waiting for the reply."""
        self._send(observe_message(obs, frames))

    def pump(self) -> None:
        """Handle the replies that have come; ask for new plans if none is asked for and poll_s has passed."""
        while self.waiting and self._receive(block=False):
            pass
        now = time.monotonic()
        if self.waiting and now - self.waiting[0][1] > self.timeout_s:
            raise TimeoutError(f"no reply from the server in {self.timeout_s:g} s ({self.waiting[0][0]} request)")
        if now - self.last_poll >= self.poll_s and all(op != "plans" for op, _ in self.waiting):
            self._send({"op": "plans", "after": self.seq})
            self.last_poll = now

    def now(self) -> float:
        """The server's clock, as estimated here."""
        return time.monotonic() + self.offset

    def setpoint(self, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The commanded (pos, vel) at t on the server's clock (default: now) from the plans received so far."""
        if self.stream is None:
            raise RuntimeError("setpoint: call start(pos) first")
        self.pump()
        return self.stream.at(self.now() if t is None else t)

    def stats(self) -> dict:
        """The server's stats of this client's controller."""
        return self._call({"op": "stats"})

    def latency_report(self) -> dict:
        """Round trips of the plan polls so far (as seen from the loop, so to within one tick): median, p95, max
        in ms."""
        return _report(self.poll_round_trips)

    def close(self) -> None:
        """Stop this client's controller on the server (if it answers within timeout_s) and close the socket."""
        try:
            if self.stream is not None:
                self._call({"op": "stop"})
        except (TimeoutError, RuntimeError):
            pass
        finally:
            self.socket.close()
            self.context.term()
