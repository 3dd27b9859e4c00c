"""The Grasp Lift Touch scene (reference-lapgym-tasks.md §4, §8.4): the procedural gallbladder and liver, the
MJCF model with its grasp equalities, and the geometry the task's tests measure on it (ray visibility of the
target, overlap with the liver, tool-tool distance). z up, mm; MuJoCo itself works in metres.

The gallbladder is a 3-D elastic flex on a box grid of NX x NY x NZ vertices bent into a pear, its fundus half's
bottom pinned to the liver bed; the liver is an ellipsoid with its top at z = 0; the target is a sphere on the
liver under the infundibulum. The tools are mocap bodies without collisions (the env sets their poses).
"""

from __future__ import annotations

import itertools

import mujoco
import numpy as np

HOOK_MM = 14.4  # the hook's collision centre beyond the cauter's tip (reference §4.2)
TARGET_RADIUS_MM = 4.5  # the white target sphere
LIVER_CENTRE_MM, LIVER_AXES_MM = np.array([0.0, 0.0, -30.0]), np.array([100.0, 70.0, 30.0])
NX, NY, NZ = 4, 9, 3  # gallbladder vertices across (x), along (y) and up (z); index = (ix * NY + iy) * NZ + iz
LENGTH_MM, WIDTH_MM, HEIGHT_MM, CENTRE_Y_MM = 70.0, 24.0, 16.0, -5.0
PIN_BELOW_Y_MM, INFUNDIBULUM_FROM_Y_MM = -12.0, 15.0
TARGET_MM = np.array([0.0, 6.0, 0.0])  # on the liver under the infundibulum half
CAMERA_MM = np.array([0.0, 130.0, 170.0])  # looks at the origin from the infundibulum side
TIMESTEP = 0.004  # s; 25 physics steps per 0.1 s control step


def gallbladder_points() -> np.ndarray:
    """(NX * NY * NZ, 3) rest positions, mm: a box grid bent into a pear (narrow infundibulum, rounded top)."""
    xs, ys, zs = np.linspace(-1, 1, NX), np.linspace(-1, 1, NY), np.linspace(0, 1, NZ)
    points = []
    for x, y, z in itertools.product(xs, ys, zs):
        width = 0.55 + 0.45 * np.sqrt(1.0 - (0.8 * y + 0.2) ** 2) * (1.0 - 0.25 * max(y, 0.0))  # the neck narrows
        points.append([0.5 * WIDTH_MM * x * width * (1.0 - 0.3 * z), 0.5 * LENGTH_MM * y + CENTRE_Y_MM,
                       HEIGHT_MM * z * width])
    return np.array(points)


def gallbladder_tetrahedra(points: np.ndarray) -> np.ndarray:
    """(E, 4) vertex indices: each grid cell cut into six tetrahedra around its main diagonal, positively oriented."""
    index = lambda ix, iy, iz: (ix * NY + iy) * NZ + iz  # noqa: E731
    tets = []
    for ix, iy, iz in itertools.product(range(NX - 1), range(NY - 1), range(NZ - 1)):
        corner = [index(ix + a, iy + b, iz + c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]  # corner[4a+2b+c]
        for order in itertools.permutations((4, 2, 1)):
            tet = [corner[0]] + [corner[k] for k in np.cumsum(order)]
            a, b, c, d = points[tet]
            if np.dot(np.cross(b - a, c - a), d - a) < 0:
                tet[1], tet[2] = tet[2], tet[1]
            tets.append(tet)
    return np.array(tets)


POINTS_MM = gallbladder_points()
PINNED = tuple(i for i, p in enumerate(POINTS_MM) if p[2] == 0.0 and p[1] <= PIN_BELOW_Y_MM)
INFUNDIBULUM = tuple(i for i, p in enumerate(POINTS_MM) if p[1] >= INFUNDIBULUM_FROM_Y_MM)


def _xml() -> str:
    points = " ".join(f"{v:.6g}" for v in (POINTS_MM / 1000.0).ravel())
    elements = " ".join(str(i) for i in gallbladder_tetrahedra(POINTS_MM).ravel())
    pins = "".join(f'<pin id="{i}"/>' for i in PINNED)
    target = TARGET_MM / 1000.0
    liver_centre, liver_axes = LIVER_CENTRE_MM / 1000.0, LIVER_AXES_MM / 1000.0
    tool = 'contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"'
    return f"""
<mujoco model="grasp_lift_touch">
  <option timestep="{TIMESTEP}" integrator="discrete" solver="Newton" tolerance="1e-6" iterations="100"
          gravity="0 0 -0.0981"/>  <!-- SOFA's scene has 9.81 mm/s^2 ("negligible", reference §4.1) -->
  <visual><global offwidth="256" offheight="256"/>
    <quality shadowsize="1024" numslices="12" numstacks="6" numquads="2"/></visual>
  <worldbody>
    <light pos="0 0.05 0.4" dir="0 0 -1" castshadow="false"/>
    <camera name="view" mode="targetbody" target="liver" pos="{' '.join(str(v / 1000.0) for v in CAMERA_MM)}"
            fovy="45"/>
    <body name="liver" pos="{liver_centre[0]} {liver_centre[1]} {liver_centre[2]}">
      <geom name="liver" type="ellipsoid" size="{liver_axes[0]} {liver_axes[1]} {liver_axes[2]}"
            rgba="0.55 0.15 0.12 1" contype="0" conaffinity="0"/>
    </body>
    <site name="target" pos="{target[0]} {target[1]} {target[2]}" size="{TARGET_RADIUS_MM / 1000.0}"
          rgba="1 1 1 1"/>
    <body name="gripper" mocap="true">  <!-- local z: from the trocar through the tip, which is the origin -->
      <geom type="capsule" fromto="0 0 -0.003 0 0 -0.25" size="0.0025" {tool}/>
      <geom type="box" pos="0 -0.0012 0.01" size="0.0015 0.0008 0.01" {tool}/>
    </body>
    <body name="gripper_jaw" mocap="true">  <!-- the moving jaw, turned about local x by the jaw angle -->
      <geom type="box" pos="0 0.0012 0.01" size="0.0015 0.0008 0.01" {tool}/>
    </body>
    <body name="cauter" mocap="true">
      <geom type="capsule" fromto="0 0 -0.003 0 0 -0.25" size="0.0025" {tool}/>
      <geom type="capsule" fromto="0 0 0 0 0 {HOOK_MM / 1000.0}" size="0.0008" {tool}/>
      <geom type="capsule" fromto="0 0 {HOOK_MM / 1000.0} 0 0.004 {HOOK_MM / 1000.0}" size="0.0008" {tool}/>
    </body>
    <flexcomp name="gallbladder" type="direct" dim="3" point="{points}" element="{elements}" radius="0.001"
              mass="0.02" rgba="0.35 0.6 0.3 1">
      <elasticity young="2e4" poisson="0.3" damping="0.005"/>  <!-- 0.02 warned of an ill-conditioned M+K solve -->
      <!-- no contacts: liver contact cost 4x the step time (passive contact warns of an ill-conditioned M+K) -->
      <contact selfcollide="none" contype="0" conaffinity="0"/>
      {pins}
    </flexcomp>
  </worldbody>
</mujoco>
"""


def build_model() -> mujoco.MjModel:
    """The scene plus one inactive connect equality per free gallbladder vertex to the grasper (the grasp)."""
    spec = mujoco.MjSpec.from_string(_xml())
    for i in range(len(POINTS_MM)):
        if i in PINNED:
            continue
        eq = spec.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, name=f"grasp_{i}", name1=f"gallbladder_{i}",
                               name2="gripper", objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[0.002, 1.0])
        eq.active = False
        eq.data = np.zeros(len(eq.data))  # anchors set when the vertex is grasped
    return spec.compile()


def farthest_points(points: np.ndarray, count: int, first: int = 0) -> np.ndarray:
    """(count,) indices of `points` (N, 3) by farthest-point sampling from index `first` (reference §4.4)."""
    chosen = [first]
    distance = np.linalg.norm(points - points[first], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def segments_hit_triangles(origin: np.ndarray, ends: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(R,) bool: whether the segment from origin (3,) to each of ends (R, 3) crosses any of triangles (F, 3, 3)
    strictly between its end points (Moeller-Trumbore), all in one unit."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = b - a, c - a  # (F, 3)
    d = ends - origin  # (R, 3), t in (0, 1) along it
    p = np.cross(d[:, None, :], e2[None])  # (R, F, 3)
    det = np.einsum("rfk,fk->rf", p, e1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a  # (F, 3)
    u = np.einsum("rfk,fk->rf", p, s) * inv
    q = np.cross(s, e1)  # (F, 3)
    v = np.einsum("rk,fk->rf", d, q) * inv
    t = np.einsum("fk,fk->f", e2, q)[None] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1 - 1e-6)
    return hit.any(axis=1)


def target_visible(camera_mm: np.ndarray, target_mm: np.ndarray, triangles_mm: np.ndarray) -> bool:
    """The geometric stand-in for the reference's white-pixel test (§4.6, §8.4): visible when the ray from the
    camera to the target's centre or to one of four rim points (0.7 radius, across the line of sight) misses every
    gallbladder surface triangle (F, 3, 3), mm."""
    sight = target_mm - camera_mm
    side = np.cross(sight, np.eye(3)[np.argmin(np.abs(sight))])  # across the line of sight
    side /= np.linalg.norm(side)
    up = np.cross(side, sight) / np.linalg.norm(sight)
    rim = 0.7 * TARGET_RADIUS_MM * np.array([side, -side, up, -up])
    ends = np.vstack([target_mm, target_mm + rim])
    return bool(not segments_hit_triangles(camera_mm, ends, triangles_mm).all())


def inside_liver(points_mm: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 3) mm inside the liver ellipsoid."""
    return np.sum(((points_mm - LIVER_CENTRE_MM) / LIVER_AXES_MM) ** 2, axis=-1) < 1.0


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Smallest distance between the segments p0-p1 and q0-q1 (3,), sampled finely (the tools' collision test)."""
    s = np.linspace(0.0, 1.0, 41)[:, None]
    p, q = p0 + s * (p1 - p0), q0 + s * (q1 - q0)
    return float(np.min(np.linalg.norm(p[:, None] - q[None], axis=-1)))
