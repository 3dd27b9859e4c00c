"""Laparoscopic instruments about a remote centre of motion (RCM, the trocar) as LapGym defines them
(reference-lapgym-tasks.md §1.1), as pure numpy functions.

The state is ptsd = [pan, tilt, spin, depth] in degrees and mm. The tool pose is

    T_tool = T_rcm · Rot(R = Rx(tilt) Ry(pan) Rz(spin)) · Trans(0, 0, depth)

with T_rcm = [x, y, z, X, Y, Z] (mm, XYZ Euler degrees, the same Rx Ry Rz product). Limits follow LapGym: a
component outside its [low, high] keeps its previous value (the others still move); a tool tip outside the
Cartesian workspace box rejects the whole move.
"""

from __future__ import annotations

import numpy as np


def rot_x(deg: float) -> np.ndarray:
    """(3, 3) rotation about x by `deg` degrees."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    """(3, 3) rotation about y by `deg` degrees."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
    """(3, 3) rotation about z by `deg` degrees."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_xyz(x_deg: float, y_deg: float, z_deg: float) -> np.ndarray:
    """sofa_env's "XYZ Euler" rotation: the product Rx(x) Ry(y) Rz(z), (3, 3)."""
    return rot_x(x_deg) @ rot_y(y_deg) @ rot_z(z_deg)


def rcm_frame(rcm: np.ndarray) -> np.ndarray:
    """T_rcm (4, 4) from [x, y, z (mm), X, Y, Z (deg)]."""
    rcm = np.asarray(rcm, dtype=np.float64)
    if rcm.shape != (6,):
        raise ValueError(f"rcm must be [x, y, z, X, Y, Z] of shape (6,), got {rcm.shape}")
    frame = np.eye(4)
    frame[:3, :3] = euler_xyz(*rcm[3:])
    frame[:3, 3] = rcm[:3]
    return frame


def tool_pose(rcm: np.ndarray, ptsd: np.ndarray) -> np.ndarray:
    """Tool-tip pose T_tool (4, 4), mm, for ptsd = [pan, tilt, spin (deg), depth (mm)] about `rcm`."""
    pan, tilt, spin, depth = np.asarray(ptsd, dtype=np.float64)
    local = np.eye(4)
    local[:3, :3] = rot_x(tilt) @ rot_y(pan) @ rot_z(spin)
    local[:3, 3] = local[:3, :3] @ np.array([0.0, 0.0, depth])  # depth along the rotated shaft axis
    return rcm_frame(rcm) @ local


def tool_tip(rcm: np.ndarray, ptsd: np.ndarray) -> np.ndarray:
    """Tool-tip position (3,), mm."""
    return tool_pose(rcm, ptsd)[:3, 3]


def apply_limits(previous: np.ndarray, target: np.ndarray, low: np.ndarray, high: np.ndarray,
                 rcm: np.ndarray | None = None, workspace: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """LapGym's limit semantics for one instrument (reference-lapgym-tasks.md §1.1).

    Args:
        previous: (n,) current ptsd(a) state; target: (n,) the commanded state.
        low, high: (n,) state limits; a component outside them keeps its previous value.
        rcm, workspace: with both, the tip (tool_tip of the first 4 components) must lie in the box
            workspace = [[x_lo, y_lo, z_lo], [x_hi, y_hi, z_hi]] mm, else the whole move is rejected.
    Returns:
        The applied state (n,) and flags {"state_limits": bool, "workspace": bool} (True = violated).
    """
    previous, target = np.asarray(previous, np.float64), np.asarray(target, np.float64)
    inside = (target >= low) & (target <= high)
    state = np.where(inside, target, previous)
    flags = {"state_limits": bool(not inside.all()), "workspace": False}
    if rcm is not None and workspace is not None:
        tip = tool_tip(rcm, state[:4])
        if np.any(tip < workspace[0]) or np.any(tip > workspace[1]):
            return previous.copy(), {**flags, "workspace": True}
    return state, flags
