"""A restartable environment process: reset and chunk requests over a pipe, for parallel rollouts.

The worker imports only the envs (no torch), starts with a "ready" message, and sends every error back instead
of raising, so the parent can fail one episode and go on. Each step's reply holds the observation with the
recorder's extras (BTM: node velocities), the info keys the metrics read, whether the episode ended, and a
frame when rendering.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
import traceback
from collections.abc import Callable

import numpy as np


def _make_env(task: str, render: bool):  # noqa: ANN202
    import mpdiff.envs as envs

    return envs.make(task, render_mode="rgb_array" if render else None)


def worker_main(conn, task: str, render: bool, make_env: Callable | None = None) -> None:  # noqa: ANN001
    """Serve reset and chunk requests on `conn` until told to close. Errors are sent back, never raised."""
    from mpdiff.tasks import get_task

    spec = get_task(task)

    def extras() -> dict[str, np.ndarray]:  # what the recorder stores beside the observation (BTM: velocities)
        return spec.extras(env) if spec.extras is not None else {}

    env = None
    try:
        env = (make_env or _make_env)(task, render)
        conn.send(("ready",))
        while True:
            msg = conn.recv()
            try:
                if msg[0] == "close":
                    break
                if msg[0] == "reset":
                    obs, _ = env.reset(seed=msg[1])
                    conn.send(("ok", obs | extras(), env.render() if render else None))
                elif msg[0] == "steps":
                    actions, paths = msg[1], msg[2]
                    out = []
                    for j, action in enumerate(actions):
                        if paths is not None:
                            env.unwrapped.set_path(paths[j])
                        obs, _, terminated, truncated, info = env.step(action)
                        info = {k: info[k] for k in spec.info_keys}
                        out.append((obs | extras(), info, terminated or truncated,
                                    env.render() if render else None))
                        if terminated or truncated:
                            break
                    conn.send(("ok", out))
            except Exception as e:  # noqa: BLE001 - reported to the parent, which fails this episode only
                conn.send(("error", f"{type(e).__name__}: {e} ({traceback.extract_tb(e.__traceback__)[-1].name})"))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        if env is not None:
            env.close()


class Worker:
    """One environment process with a pipe; restartable."""

    def __init__(self, task: str, render: bool, make_env: Callable | None = None, timeout_s: float = 120.0) -> None:
        self.task, self.render, self.make_env, self.timeout_s = task, render, make_env, timeout_s
        self.start()

    startup_s = 300.0  # importing MuJoCo and building the env may take a while on a busy machine

    def start(self) -> None:
        self.ready = False
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=worker_main, args=(child, self.task, self.render, self.make_env),
                                   daemon=True)
        self.process.start()
        child.close()

    def send(self, msg: tuple) -> str | None:
        """Send a request; the failure reason if the worker is gone."""
        try:
            self.conn.send(msg)
            return None
        except (BrokenPipeError, OSError):
            return f"worker crashed (exit code {self.process.exitcode})"

    def receive(self, deadline: float) -> tuple[tuple | None, str | None]:
        """The reply, or None and the failure reason (crash, timeout, error in the env). A new worker's start-up
        does not count against the deadline."""
        try:
            if not self.ready:
                if not self.conn.poll(self.startup_s):
                    return None, f"worker did not start within {self.startup_s:.0f} s"
                if self.conn.recv()[0] != "ready":
                    return None, "worker sent no ready message"
                self.ready = True
                deadline = time.monotonic() + self.timeout_s
            if not self.conn.poll(max(0.0, deadline - time.monotonic())):
                return None, f"worker timed out (no reply within {self.timeout_s:.0f} s)"
            reply = self.conn.recv()
        except (EOFError, OSError, ConnectionResetError):
            self.process.join(timeout=5)
            return None, f"worker crashed (exit code {self.process.exitcode})"
        if reply[0] == "error":
            return None, f"env error: {reply[1]}"
        return reply, None

    def restart(self) -> None:
        self.process.kill()
        self.process.join(timeout=10)
        self.conn.close()
        self.start()

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self.conn.send(("close",))
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
