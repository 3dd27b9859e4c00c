"""RCM instrument kinematics against hand-derived geometry (reference-lapgym-tasks.md §1.1, §2.2)."""

import math

import numpy as np

from mpdiff.envs.kinematics import apply_limits, euler_xyz, tool_pose, tool_tip

THETA = math.degrees(math.atan2(80, 60))  # 53.13 deg, the BTM sheet diagonal
LEFT_RCM = np.array([-144.0, 108.0, 0.0, -90.0, -THETA, 0.0])
RIGHT_RCM = np.array([144.0, 108.0, 0.0, -90.0, THETA, 0.0])


def test_btm_initial_state_puts_the_tips_on_the_corners() -> None:
    np.testing.assert_allclose(tool_tip(LEFT_RCM, [0, 0, 0, -130]), [-40, 30, 0], atol=1e-9)
    np.testing.assert_allclose(tool_tip(RIGHT_RCM, [0, 0, 0, -130]), [40, 30, 0], atol=1e-9)


def test_btm_pan_swings_the_corner_in_the_sheet_plane_about_the_rcm() -> None:
    # pan's axis is the world -z axis, so the tip stays at z = 0, 130 mm from the RCM, turned by the pan angle
    for pan in (-30.0, 10.0, 45.0):
        tip = tool_tip(LEFT_RCM, [pan, 0, 0, -130])
        assert abs(tip[2]) < 1e-9
        radial = tip[:2] - LEFT_RCM[:2]
        assert abs(np.linalg.norm(radial) - 130) < 1e-9
        start = np.array([-40.0, 30.0]) - LEFT_RCM[:2]
        cross = start[0] * radial[1] - start[1] * radial[0]
        angle = math.degrees(math.atan2(cross, start @ radial))
        assert abs(angle - (-pan)) < 1e-9  # a positive pan about -z turns clockwise seen from +z


def test_depth_slides_along_the_shaft_and_spin_keeps_the_tip() -> None:
    rcm = np.array([10.0, -5.0, 100.0, 20.0, -30.0, 45.0])
    a, b = tool_tip(rcm, [12, -7, 0, -50]), tool_tip(rcm, [12, -7, 0, -80])
    axis = tool_pose(rcm, [12, -7, 0, -50])[:3, 2]
    np.testing.assert_allclose(b - a, -30 * axis, atol=1e-9)
    np.testing.assert_allclose(tool_tip(rcm, [12, -7, 90, -50]), a, atol=1e-9)


def test_euler_xyz_is_the_product_rx_ry_rz() -> None:
    r = euler_xyz(90, 0, 0)
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    r = euler_xyz(0, 90, 90)  # Ry(90) Rz(90): x -> y (by Rz) -> y (Ry keeps y)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_limits_mask_components_and_reject_moves_outside_the_workspace() -> None:
    low, high = np.array([-45.0, -156.0]), np.array([45.0, 0.0])
    state, flags = apply_limits(np.array([10.0, -100.0]), np.array([50.0, -90.0]), low, high)
    np.testing.assert_array_equal(state, [10.0, -90.0])  # pan kept, depth applied
    assert flags == {"state_limits": True, "workspace": False}
    low4, high4 = np.array([-45.0, -1, -1, -156]), np.array([45.0, 1, 1, 0])
    box = np.array([[-100.0, -100, -1], [0.0, 100, 1]])
    prev = np.array([0.0, 0, 0, -130])
    state, flags = apply_limits(prev, np.array([0.0, 0, 0, -150]), low4, high4, LEFT_RCM, box)
    np.testing.assert_array_equal(state, [0.0, 0, 0, -150])
    # pan -45 swings the tip towards +x past x = 0: the whole move is rejected
    state, flags = apply_limits(prev, np.array([-45.0, 0, 0, -150]), low4, high4, LEFT_RCM, box)
    assert flags["workspace"] and np.array_equal(state, prev)
