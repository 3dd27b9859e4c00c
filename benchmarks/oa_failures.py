"""Where obstacle-avoidance rollouts fail, and which way they approach the second row, from `mpdiff eval` results.

    python benchmarks/oa_failures.py RESULT.json [RESULT.json ...]

Reads each result's RESULT.episodes.jsonl and RESULT.paths.npz (written by `mpdiff eval --task oa`) and prints, per
result: the successes; the contacts by obstacle (the environment's names: l1_mid; row 2's l2_top at x = 425 mm,
the left one, and l2_bot at 575 mm, each split into the side facing the gap between them and the outer side; row 3's
l3_top, l3_mid, l3_bot from left to right); and the tool's x where it first reaches y = 20 mm, 60 mm before row 2,
in five bins: wide left (x < 400 mm), undecided left (400-450), the gap (450-550), undecided right (550-600), wide right
(> 600). A policy that threads row 2's gap precisely has few inner contacts; one that goes round it has few
episodes in the gap bin. Say what a change of success comes from (learning.md 1.7, DP-T under latency) before
calling it a fix.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mpdiff.envs.oa import OBSTACLES

APPROACH_Y = 20.0  # mm, 60 mm before row 2 (y = 80 mm)
ROUTE_EDGES = (400.0, 450.0, 550.0, 600.0)  # mm
ROUTES = ("wide left", "undecided left", "gap", "undecided right", "wide right")
CENTRES = {name: (1000 * x, 1000 * y) for name, (x, y, _) in OBSTACLES.items()}  # mm, the paths' unit


def contact_obstacle(end: np.ndarray) -> str:
    """The obstacle nearest to the (2,) end point (mm) of an episode that ended on a contact, with row 2's split
    by side: "l2_top inner" faces the gap between l2_top and l2_bot."""
    name = min(CENTRES, key=lambda k: np.hypot(*(end - CENTRES[k])))
    if name.startswith("l2_"):
        x_gap = (CENTRES["l2_top"][0] + CENTRES["l2_bot"][0]) / 2
        inner = abs(end[0] - x_gap) < abs(CENTRES[name][0] - x_gap)
        return f"{name} {'inner' if inner else 'outer'}"
    return name


def approach_route(path: np.ndarray) -> str | None:
    """The route bin of a (T, 2) path (mm) where it first reaches APPROACH_Y, None if it never does."""
    reached = np.flatnonzero(path[:, 1] >= APPROACH_Y)
    return ROUTES[int(np.searchsorted(ROUTE_EDGES, path[reached[0], 0]))] if reached.size else None


def summarise(result: Path) -> dict:
    """{"successes": int, "episodes": int, "contacts": {obstacle (contact_obstacle's names): count}, "routes":
    {ROUTES entry: count}} of an OA result; episodes that recorded no path (none of their steps ran) count in
    neither. Raises ValueError for a result of another task, FileNotFoundError for a missing file."""
    meta = json.loads(result.read_text())
    if meta.get("task") != "oa":
        raise ValueError(f"a result of task {meta.get('task')!r}, not oa")
    files = meta.get("files") or {}
    episodes_file = result.parent / files.get("episodes", f"{result.stem}.episodes.jsonl")
    paths_file = result.parent / files.get("paths", f"{result.stem}.paths.npz")
    episodes = [json.loads(line) for line in episodes_file.read_text().splitlines()]
    contacts: dict[str, int] = {}
    routes = dict.fromkeys(ROUTES, 0)
    with np.load(paths_file) as paths:
        for e in episodes:
            key = f"ep_{e['index']:04d}"
            if key not in paths.files or len(paths[key]) == 0:
                continue
            path = paths[key]
            if e.get("contact"):
                name = contact_obstacle(path[-1])
                contacts[name] = contacts.get(name, 0) + 1
            route = approach_route(path)
            if route is not None:
                routes[route] += 1
    return {"successes": sum(e["success"] for e in episodes), "episodes": len(episodes),
            "contacts": dict(sorted(contacts.items())), "routes": routes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", type=Path, help="`mpdiff eval --task oa` result files (RESULT.json)")
    status = 0
    for result in ap.parse_args().results:
        try:
            s = summarise(result)
        except FileNotFoundError as e:
            print(f"{result}: {e.filename} is missing (mpdiff eval --task oa writes it beside the result)",
                  file=sys.stderr)
            status = 2
            continue
        except (ValueError, KeyError, json.JSONDecodeError) as e:
            print(f"{result}: not an OA result of mpdiff eval ({e})", file=sys.stderr)
            status = 2
            continue
        contacts = ", ".join(f"{k} {v}" for k, v in s["contacts"].items()) or "none"
        routes = ", ".join(f"{k} {v}" for k, v in s["routes"].items())
        print(f"{result}: {s['successes']}/{s['episodes']} succeeded; contacts: {contacts}; at y = 20 mm: {routes}")
    sys.exit(status)


if __name__ == "__main__":
    main()
