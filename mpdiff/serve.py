"""`mpdiff serve RUN --port P`: a trained agent behind a ZeroMQ socket, observations in, setpoints out.

Each client (a robot's control loop) gets its own `mpdiff.deploy.Controller` with a planning thread. Requests and
replies are msgpack maps; every reply has "ok" (and "error" when false):

    {"op": "start", "pos": [D floats]}           -> {"ok", "action_dim", "obs": {key: width}, "rate_hz"}
    {"op": "observe", "obs": {key: [floats]}}    -> {"ok"}          once per control step, the task's keys
    {"op": "setpoint"}                           -> {"ok", "pos": [D], "vel": [D], "t"}
    {"op": "stats"}                              -> {"ok", "misses", "joins", "latency_ms"}
    {"op": "stop"}                               -> {"ok"}          ends this client's controller

A malformed request (not msgpack, not a map, unknown op, missing or extra keys, wrong widths, non-numbers, NaN,
over `max_bytes`) gets {"ok": false, "error": "..."} and a line in the log; the server never stops for it, and one
ROUTER socket serves the clients in turn, so none blocks another. Loopback only unless --host says otherwise.
Needs the `serve` extra (pyzmq, msgpack).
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
MAX_BYTES = 1 << 20  # the largest request accepted (1 MiB): a camera frame of 256 x 256 x 3 is 196 KiB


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


class Server:
    """The request loop of `mpdiff serve`; `serve_forever` until `close`."""

    def __init__(self, agent: Agent, address: str, *, rate_hz: float = 1000.0, max_bytes: int = MAX_BYTES) -> None:
        if agent.spec.image_keys:
            raise InputError("mpdiff serve: camera policies are not served yet (frames over the socket)")
        zmq, self.msgpack = _modules()
        self.agent, self.rate_hz, self.max_bytes = agent, rate_hz, max_bytes
        self.obs_widths = {k: int(agent.normalizer.offset[k].size) for k in agent.spec.stored_keys
                           if k != agent.spec.action_key}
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
        allowed = {"start": {"op", "pos"}, "observe": {"op", "obs"}, "setpoint": {"op"}, "stats": {"op"},
                   "stop": {"op"}}
        if op not in allowed:
            raise BadRequest(f"unknown op {op!r}; one of {', '.join(allowed)}")
        if set(request) != allowed[op]:
            raise BadRequest(f"{op}: expected the keys {sorted(allowed[op])}, got {sorted(request)}")
        if op == "start":
            self._stop(client)
            ctrl = Controller(self.agent, _floats(request["pos"], self.action_dim, "pos"), rate_hz=self.rate_hz)
            self.controllers[client] = ctrl
            return {"ok": True, "action_dim": self.action_dim, "obs": self.obs_widths, "rate_hz": self.rate_hz}
        ctrl = self.controllers.get(client)
        if ctrl is None:
            raise BadRequest(f'{op}: send {{"op": "start", "pos": [...]}} first')
        if op == "observe":
            obs = request["obs"]
            if not isinstance(obs, dict) or set(obs) != set(self.obs_widths):
                got = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
                raise BadRequest(f"observe: obs must hold the keys {sorted(self.obs_widths)}, got {got}")
            ctrl.observe({k: _floats(v, self.obs_widths[k], f"obs[{k!r}]") for k, v in obs.items()})
            if ctrl._thread is None:  # plan once there is a history
                ctrl.start()
            return {"ok": True}
        if op == "setpoint":
            t = ctrl.clock()
            pos, vel = ctrl.setpoint(t)
            return {"ok": True, "pos": pos.tolist(), "vel": vel.tolist(), "t": t}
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

    def observe(self, obs: dict) -> None:
        self._ok({"op": "observe", "obs": {k: [float(v) for v in np.ravel(x)] for k, x in obs.items()}})

    def setpoint(self) -> tuple[np.ndarray, np.ndarray]:
        reply = self._ok({"op": "setpoint"})
        return np.asarray(reply["pos"]), np.asarray(reply["vel"])

    def stats(self) -> dict:
        return self._ok({"op": "stats"})

    def latency_report(self) -> dict:
        """Round-trip times of the requests so far: median, p95 and max in ms."""
        ms = 1000 * np.asarray(self.round_trips)
        return {"requests": int(ms.size), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
                "max_ms": float(ms.max())}

    def close(self) -> None:
        self.socket.close()
        self.context.term()
