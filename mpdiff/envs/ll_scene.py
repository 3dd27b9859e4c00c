"""The Ligating Loop scene (reference-lapgym-tasks.md §5, §8.5): the tube's tetrahedral flex, the snare's wire as a
chain of links under the mocap instrument with its retraction equalities, the painted band, the MJCF model, and
the geometry on it (the closure's retraction depths, point-segment distances, surface interpolation weights).
Tube frame: the wall at z = 0, the tube along +z; mm, degrees; MuJoCo itself works in metres.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from mpdiff.envs.kinematics import tool_pose

RCM = np.array([-50.0, 0.0, 65.0, 0.0, 90.0, 0.0])  # shaft along +x in the plane z = 65 mm
START_PTSD = np.array([0.0, 0.0, 180.0, 30.0])  # the start pose (deg, mm), in which the wire chain is built

TUBE_R_IN_MM, TUBE_R_OUT_MM, TUBE_LENGTH_MM = 8.0, 10.0, 50.0
TUBE_ANGLES, TUBE_LAYERS = 12, 5  # vertices around and along the tube: 30 deg and 12.5 mm apart
BAND_Z_MM = (35.0, 43.0)  # band_start 50 - 15, width 8 (reference §5.1)

LOOP_LENGTH_MM = 2 * math.pi * 20.0  # the reference's loop radius 20 mm
LOOP_LINKS = 30  # free links at closure 0
LINK_MM = LOOP_LENGTH_MM / LOOP_LINKS
LOOP_RADIUS_MM = 1.0
BENDING_STIFFNESS = 1e-3  # N m / rad per hinge: the open loop sags about 5 mm under 0.1 g
LEG_ANGLE = math.radians(45.0)  # both wires leave the tip at this angle to the shaft
HOLD_TIMECONST, ENTRY_TIMECONST = 0.002, 0.05  # s: connects of the points inside the shaft, of the one entering
MAX_RETRACT_MM = 27 * LINK_MM  # closure 1: the reference's 54 of 60 points inside the shaft
SHAFT_RADIUS_MM, SHAFT_LENGTH_MM = 1.5, 100.0
BAND_TILES = 24  # the band is drawn as a ring of tiles
TIMESTEP = 0.004  # s; 25 physics steps per 0.1 s control step
CAMERA_MM, CAMERA_QUAT, CAMERA_FOVY_DEG = (70.0, 70.0, 120.0), (0.881, -0.278, 0.365, 0.115), 38.0

XML = f"""
<mujoco model="ligating_loop">
  <option timestep="{TIMESTEP}" integrator="discrete" solver="Newton" tolerance="1e-6" gravity="0 -0.981 0"/>
  <visual><global offwidth="256" offheight="256"/>
    <quality shadowsize="1024" numslices="12" numstacks="6" numquads="2"/></visual>
  <worldbody>
    <light pos="0.03 0.15 0.12" dir="-0.2 -1 -0.5" castshadow="false"/>
    <camera name="view" pos="{CAMERA_MM[0] / 1000} {CAMERA_MM[1] / 1000} {CAMERA_MM[2] / 1000}"
            quat="{' '.join(map(str, CAMERA_QUAT))}" fovy="{CAMERA_FOVY_DEG}"/>
    <geom type="box" pos="0 0 -0.0025" size="0.05 0.05 0.0025" rgba="0.6 0.6 0.6 1" contype="0" conaffinity="0"/>
    <body name="tool" mocap="true">  <!-- local z: along the shaft, from the RCM to the tip -->
      <geom type="capsule" fromto="0 0 {-SHAFT_LENGTH_MM / 1000} 0 0 -0.0005" size="{SHAFT_RADIUS_MM / 1000}"
            rgba="0.7 0.7 0.75 1" contype="0" conaffinity="0"/>
    </body>
    <flexcomp name="tube" type="direct" dim="3" dof="trilinear" cellcount="1 1 2" radius="0.0005" mass="0.01"
              rgba="0.35 0.5 0.9 1" point="{{points}}" element="{{elements}}">
      <elasticity young="5e4" poisson="0.3" damping="0.01"/>
      <contact selfcollide="none" condim="1" solref="0.004 1" contype="1" conaffinity="2"/>
      <pin gridrange="0 0 0 1 1 0"/>  <!-- the cage nodes in the wall (z = 0) -->
    </flexcomp>
  </worldbody>
</mujoco>
"""


def tube_points() -> np.ndarray:
    """(TUBE_LAYERS * TUBE_ANGLES * 2, 3) rest positions of the tube vertices, mm; index (layer, angle, radial)."""
    layer, angle, radial = np.meshgrid(np.arange(TUBE_LAYERS), np.arange(TUBE_ANGLES), (0, 1), indexing="ij")
    r = np.where(radial == 1, TUBE_R_OUT_MM, TUBE_R_IN_MM)
    a = 2 * np.pi * angle / TUBE_ANGLES
    z = TUBE_LENGTH_MM * layer / (TUBE_LAYERS - 1)
    return np.stack([r * np.cos(a), r * np.sin(a), z], axis=-1).reshape(-1, 3)


def tube_vertex(layer: int, angle: int, radial: int) -> int:
    """Index of the tube vertex in `layer`, at `angle` (wrapping around), inner (0) or outer (1)."""
    return (layer * TUBE_ANGLES + angle % TUBE_ANGLES) * 2 + radial


def tube_elements(points: np.ndarray) -> np.ndarray:
    """(E, 4) tetrahedra: each hexahedral cell split into 6 around its main diagonal (Kuhn), positively oriented."""
    steps = ((1, 0, 0), (0, 1, 0), (0, 0, 1))
    orders = [(a, b, c) for a in range(3) for b in range(3) for c in range(3) if len({a, b, c}) == 3]
    tets = []
    for layer in range(TUBE_LAYERS - 1):
        for angle in range(TUBE_ANGLES):
            for order in orders:
                corner, tet = np.zeros(3, int), [tube_vertex(layer, angle, 0)]
                for axis in order:
                    corner = corner + steps[axis]
                    tet.append(tube_vertex(layer + corner[0], angle + corner[1], corner[2]))
                a, b, c, d = points[tet]
                if np.dot(np.cross(b - a, c - a), d - a) < 0:
                    tet[2], tet[3] = tet[3], tet[2]
                tets.append(tet)
    return np.array(tets)


def loop_rest_points() -> np.ndarray:
    """(LOOP_LINKS + 2, 3) rest points of the wire in the tool frame (x normal to the loop, z along the shaft), mm.

    A teardrop: two straight legs from the tip at +/-LEG_ANGLE joined by a circular arc, LOOP_LENGTH_MM long,
    from point 0 (clamped at the tip) to point LOOP_LINKS (back at the tip), then one link into the shaft."""
    rho = LOOP_LENGTH_MM / (2 / math.tan(LEG_ANGLE) + math.pi + 2 * LEG_ANGLE)  # arc radius
    leg, centre = rho / math.tan(LEG_ANGLE), rho / math.sin(LEG_ANGLE)
    points = []
    for s in np.arange(LOOP_LINKS + 1) * LINK_MM:
        if s <= leg or s >= LOOP_LENGTH_MM - leg:
            t, side = (s, 1.0) if s <= leg else (LOOP_LENGTH_MM - s, -1.0)
            points.append((0.0, side * t * math.sin(LEG_ANGLE), t * math.cos(LEG_ANGLE)))
        else:
            phi = math.pi / 2 + LEG_ANGLE - (s - leg) / rho  # from the arc centre, measured from +z towards +y
            points.append((0.0, rho * math.sin(phi), centre + rho * math.cos(phi)))
    points.append((0.0, 0.0, -LINK_MM))
    return np.array(points)


def _link_frames(points: np.ndarray) -> list[np.ndarray]:
    """(4, 4) frames of the links in the tool frame: origin at point i, x along the link, z the loop normal."""
    frames = []
    for a, b in zip(points[:-1], points[1:], strict=True):
        x = (b - a) / np.linalg.norm(b - a)
        z = np.array([1.0, 0.0, 0.0])
        frame = np.eye(4)
        frame[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        frame[:3, 3] = a / 1000.0
        frames.append(frame)
    return frames


def build_model() -> mujoco.MjModel:
    """The scene: the tube flex, and the wire as a chain of links under the tool (link 0 fixed to it, the others
    on two bending hinges each), with one connect equality per wire point for the retraction (all inactive)."""
    points = tube_points()
    xml = XML.replace("{points}", " ".join(f"{v:.6f}" for v in points.ravel() / 1000.0))
    spec = mujoco.MjSpec.from_string(xml.replace("{elements}", " ".join(map(str, tube_elements(points).ravel()))))
    pose = tool_pose(RCM, START_PTSD)  # the chain is built in the start pose
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, pose[:3, :3].ravel())
    tool = spec.body("tool")
    tool.pos, tool.quat = pose[:3, 3] / 1000.0, quat
    parent, parent_frame = tool, np.eye(4)
    link_mass = 0.003 / LOOP_LINKS  # 3 g of wire
    for i, frame in enumerate(_link_frames(loop_rest_points())):
        rel = np.linalg.inv(parent_frame) @ frame
        mujoco.mju_mat2Quat(quat, rel[:3, :3].ravel())
        body = parent.add_body(name=f"link_{i}", pos=rel[:3, 3], quat=quat)
        if i > 0:  # link 0 is clamped to the tip
            for axis in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):  # in the loop's plane, out of it
                body.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis, stiffness=BENDING_STIFFNESS,
                               damping=2e-5, armature=1e-8)
        body.add_geom(name=f"wire_{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, LINK_MM / 1000, 0, 0],
                      size=[LOOP_RADIUS_MM / 1000, 0, 0], mass=link_mass, contype=2, conaffinity=1, condim=1,
                      solref=[0.004, 1.0], rgba=[0.85, 0.15, 0.15, 1])
        parent, parent_frame = body, frame
    for j in range(1, LOOP_LINKS + 2):  # point j is the origin of link j; the last one is the end of the last link
        eq = spec.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, name=f"retract_{j}", objtype=mujoco.mjtObj.mjOBJ_BODY,
                               name1=f"link_{min(j, LOOP_LINKS)}", name2="tool", solref=[HOLD_TIMECONST, 1.0])
        data = np.zeros(len(eq.data))
        data[0] = LINK_MM / 1000 if j > LOOP_LINKS else 0.0
        eq.data, eq.active = data, False
    band = spec.worldbody.add_body(name="band")  # drawn only; `render` moves it with the band's centre
    for k in range(BAND_TILES):
        a = 2 * math.pi * (k + 0.5) / BAND_TILES
        r = (TUBE_R_OUT_MM + 0.6) / 1000
        band.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=[r * math.cos(a), r * math.sin(a), sum(BAND_Z_MM) / 2000],
                      quat=[math.cos(a / 2), 0, 0, math.sin(a / 2)], contype=0, conaffinity=0, group=1,
                      size=[0.0002, (TUBE_R_OUT_MM + 0.6) * math.tan(math.pi / BAND_TILES) / 1000,
                            (BAND_Z_MM[1] - BAND_Z_MM[0]) / 2000], rgba=[0.95, 0.85, 0.2, 1])
    model = spec.compile()
    retract = [model.eq(f"retract_{j}").id for j in range(1, LOOP_LINKS + 2)]
    model.eq_data[retract, 3:6] = 0.0  # the anchors on the shaft axis are set per step (the compiler put the rest pose)
    return model


def retraction(closure: float) -> np.ndarray:
    """(LOOP_LINKS + 1,) depth behind the tip (mm) of wire points 1 .. LOOP_LINKS + 1 for a closure in [0, 1];
    NaN for a point still in the free loop. Points from the wire's end are pulled in, one link apart."""
    r = closure * MAX_RETRACT_MM + LINK_MM  # the end link always stays in the shaft
    from_end = (LOOP_LINKS + 1 - np.arange(1, LOOP_LINKS + 2)) * LINK_MM
    depth = r - from_end
    return np.where(depth >= -1e-9, np.maximum(depth, 0.0), np.nan)


def segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(P,) distance of each point (P, 3) to the nearest of the segments (L, 2, 3); inf without segments."""
    if len(segments) == 0:
        return np.full(len(points), np.inf)
    a, ab = segments[:, 0], segments[:, 1] - segments[:, 0]  # (L, 3)
    t = np.einsum("plk,lk->pl", points[:, None] - a[None], ab) / np.maximum(np.einsum("lk,lk->l", ab, ab), 1e-12)
    nearest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]  # (P, L, 3)
    return np.linalg.norm(points[:, None] - nearest, axis=-1).min(axis=1)


def surface_weights(z_mm: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """(P, V) bilinear weights of outer-surface points at (z, angle) over the tube vertices."""
    weights = np.zeros((len(z_mm), TUBE_LAYERS * TUBE_ANGLES * 2))
    dz, da = TUBE_LENGTH_MM / (TUBE_LAYERS - 1), 360.0 / TUBE_ANGLES
    for p, (z, a) in enumerate(zip(z_mm, angle_deg, strict=True)):
        layer, angle = min(int(z // dz), TUBE_LAYERS - 2), int(a // da)
        u, v = z / dz - layer, a / da - angle
        for dl, wl in ((0, 1 - u), (1, u)):
            for dk, wk in ((0, 1 - v), (1, v)):
                weights[p, tube_vertex(layer + dl, angle + dk, 1)] += wl * wk
    return weights
