"""pybullet simulation of grasps and pokes on one object (DIRECT mode, CPU only, no GL context).

The object is a static concave triangle mesh in the simulator frame (ActiveVT: metres, bbox
centre at the origin), so contacts hit the real surface and not its hull. A grasp places the
hand of ``t2s_data.hand`` on the convex hull along an action direction and closes the fingers
under position control; a finger stops when it touches the object. A poke moves one sensor pad
straight towards the bbox centre and stops at the first contact, found by pybullet ray tests
across the pad's gel face; like the hand's pads it then yields ``HandConfig.gel_indent``.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import MeshError
from .hand import FINGERS, HandConfig, hand_urdf
from .sphere import tangent_frame

log = logging.getLogger(__name__)

MAX_RAYS_PER_BATCH = 16_383  # pybullet rayTestBatch limit (PROTOCOLS.md)


@dataclass(frozen=True)
class GraspConfig:
    offset: float = 0.013  # hand's palm placed this far outside the hull along its normal (metres)
    ray_distance: float = 2.0  # grasp rays start this far from the origin
    time_step: float = 1.0 / 240.0
    max_steps: int = 120  # per grasp
    settle_tol: float = 1e-3  # rad: a finger whose angle changes less than this per step has stopped

    def as_dict(self) -> dict:
        return asdict(self)


def import_pybullet():
    """``import pybullet`` without its build-time banner on stdout (the CLIs print through rich)."""
    import os
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        import pybullet
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)
    return pybullet


def hull_planes(vertices: np.ndarray) -> np.ndarray:
    """(H, 4) outward hull planes (n, e) with n·x + e <= 0 inside (scipy Qhull)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(np.asarray(vertices, np.float64)).equations
    except (QhullError, ValueError) as exc:
        raise MeshError(f"no convex hull (flat or degenerate mesh): {str(exc).splitlines()[0][:200]}") from None


def ray_hull(origin: np.ndarray, direction: np.ndarray, planes: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """First entry of the ray origin + t·direction (t >= 0) into the hull: (point, outward normal) or None."""
    n, e = planes[:, :3], planes[:, 3]
    nd = n @ direction
    s = -(n @ origin + e)  # constraint: t·nd <= s
    t_in, t_out, k_in = 0.0, np.inf, -1
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = s / nd
    for k in np.flatnonzero(np.abs(nd) < 1e-15):
        if s[k] < 0:
            return None
    enter = nd < -1e-15
    leave = nd > 1e-15
    if enter.any():
        k_in = int(np.flatnonzero(enter)[np.argmax(ratio[enter])])
        t_in = max(0.0, float(ratio[k_in]))
    if leave.any():
        t_out = float(ratio[leave].min())
    if t_in > t_out or k_in < 0:
        return None
    return origin + t_in * direction, n[k_in] / np.linalg.norm(n[k_in])


MAX_SHAPE_FACES = 100_000  # faces per pybullet mesh shape (its index arrays fail above ~175k faces)


def mesh_chunks(V: np.ndarray, F: np.ndarray, max_faces: int = MAX_SHAPE_FACES):
    """The mesh as pieces of at most ``max_faces`` faces, each (vertices, faces) with its own indices;
    together they are the same surface (a small mesh is one piece, itself)."""
    if len(F) <= max_faces:
        yield V, F
        return
    for s in range(0, len(F), max_faces):
        used, local = np.unique(F[s:s + max_faces], return_inverse=True)
        yield V[used], local.reshape(-1, 3)


class ObjectWorld:
    """A pybullet DIRECT client holding one static concave object mesh (simulator frame)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        pb = import_pybullet()
        self.pb = pb
        self.cid = pb.connect(pb.DIRECT)
        V = np.asarray(vertices, np.float64)
        F = np.asarray(faces, np.int64)
        self.bodies: list[int] = []
        try:
            for Vc, Fc in mesh_chunks(V, F):  # pybullet's index limit: one static body per chunk
                shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=Vc.tolist(), indices=Fc.ravel().tolist(),
                                                flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=self.cid)
                if shape < 0:
                    raise MeshError("pybullet could not create a collision shape from the mesh")
                body = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, physicsClientId=self.cid)
                if body < 0:
                    raise MeshError("pybullet could not create a body from the mesh")
                self.bodies.append(body)
            self.body = self.bodies[0]
        except pb.error as exc:
            self.close()
            raise MeshError(f"pybullet cannot load the mesh: {exc}") from None
        except MeshError:
            self.close()
            raise
        pb.setGravity(0, 0, 0, physicsClientId=self.cid)

    def ray_test(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Hit fraction in [0, 1] of each segment origin→end against the object (1 = no hit)."""
        out = np.ones(len(origins))
        for s in range(0, len(origins), MAX_RAYS_PER_BATCH):
            res = self.pb.rayTestBatch(origins[s:s + MAX_RAYS_PER_BATCH].tolist(), ends[s:s + MAX_RAYS_PER_BATCH].tolist(),
                                       physicsClientId=self.cid)
            for i, r in enumerate(res):
                if r[0] in self.bodies:
                    out[s + i] = r[2]
        return out

    def close(self) -> None:
        if getattr(self, "cid", -1) >= 0:
            try:
                self.pb.disconnect(physicsClientId=self.cid)
            except Exception:  # already gone
                pass
            self.cid = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass(frozen=True)
class GraspResult:
    sensor_pos: np.ndarray  # (4, 3) gel centres, simulator frame
    sensor_rot: np.ndarray  # (4, 3, 3) sensor axes as columns
    joint_angles: np.ndarray  # (4,) rad when the fingers stopped
    contact: np.ndarray  # (4,) bool: the finger touched the object (physics contact)


class Hand:
    """The generated hand loaded into an ObjectWorld (fixed base, moved between grasps)."""

    def __init__(self, world: ObjectWorld, hand: HandConfig = HandConfig(), grasp: GraspConfig = GraspConfig()):
        pb, cid = world.pb, world.cid
        self.world, self.cfg, self.grasp_cfg = world, hand, grasp
        with tempfile.TemporaryDirectory(prefix="t2s-hand-") as d:
            path = Path(d) / "t2s_hand.urdf"
            path.write_text(hand_urdf(hand))
            self.body = pb.loadURDF(str(path), useFixedBase=True, physicsClientId=cid)
        names = {pb.getJointInfo(self.body, j, physicsClientId=cid)[1].decode(): j
                 for j in range(pb.getNumJoints(self.body, physicsClientId=cid))}
        self.joints = [names[f"{f}_knuckle"] for f in FINGERS]
        self.sensors = [names[f"{f}_distal"] for f in FINGERS]  # a link's index = its parent joint's
        pb.setPhysicsEngineParameter(fixedTimeStep=grasp.time_step, physicsClientId=cid)
        for j in range(pb.getNumJoints(self.body, physicsClientId=cid)):
            pb.changeDynamics(self.body, j, linearDamping=0, angularDamping=0, physicsClientId=cid)

    def place(self, position: np.ndarray, rotation: np.ndarray) -> None:
        """Hand frame at ``position`` with axes ``rotation`` (columns), fingers open."""
        from scipy.spatial.transform import Rotation

        pb, cid = self.world.pb, self.world.cid
        q = Rotation.from_matrix(rotation).as_quat()  # x, y, z, w like pybullet
        pb.resetBasePositionAndOrientation(self.body, list(map(float, position)), list(map(float, q)),
                                           physicsClientId=cid)
        for j, d in zip(self.joints, self.sensors):
            pb.resetJointState(self.body, j, self.cfg.q_open, 0.0, physicsClientId=cid)
            pb.resetJointState(self.body, d, 0.0, 0.0, physicsClientId=cid)

    def close_fingers(self) -> GraspResult:
        """Close all fingers under position control; a finger stops (holds) at its first contact."""
        pb, cid, body, cfg = self.world.pb, self.world.cid, self.body, self.cfg
        links = [(j, s) for j, s in zip(self.joints, self.sensors)]
        target = [cfg.q_close] * 4
        moving = [True] * 4
        contact = np.zeros(4, bool)

        both = self.joints + self.sensors

        def command(q):
            # knuckles towards their targets; distal joints keep the gel facing the approach (π/2 − q)
            targets = list(target) + [float(cfg.q_open - x) for x in q]
            pb.setJointMotorControlArray(body, both, pb.POSITION_CONTROL, targetPositions=targets,
                                         forces=[cfg.max_torque] * 4 + [4.0 * cfg.max_torque] * 4,
                                         physicsClientId=cid)

        for j in self.joints:
            pb.changeDynamics(body, j, maxJointVelocity=cfg.max_velocity, physicsClientId=cid)
        prev = np.array([s[0] for s in pb.getJointStates(body, self.joints, physicsClientId=cid)])
        for _ in range(self.grasp_cfg.max_steps):
            command(prev)
            pb.stepSimulation(physicsClientId=cid)
            q = np.array([s[0] for s in pb.getJointStates(body, self.joints, physicsClientId=cid)])
            for k, (j, s) in enumerate(links):
                if not moving[k]:
                    continue
                touching = any(bool(pb.getContactPoints(body, o, linkIndexA=link, physicsClientId=cid))
                               for o in self.world.bodies for link in (j, s))
                if touching:  # stop on contact: hold the finger where it is
                    contact[k], moving[k], target[k] = True, False, float(q[k])
                elif abs(q[k] - cfg.q_close) < self.grasp_cfg.settle_tol or (
                        abs(q[k] - prev[k]) < 1e-6 and q[k] < cfg.q_open - 0.05):
                    moving[k] = False  # reached its limit or blocked
            prev = q
            if not any(moving):
                break
        q = np.array([s[0] for s in pb.getJointStates(body, self.joints, physicsClientId=cid)])
        pos = np.empty((4, 3))
        rot = np.empty((4, 3, 3))
        for k, link in enumerate(self.sensors):
            st = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=cid)
            pos[k] = st[4]
            rot[k] = np.asarray(pb.getMatrixFromQuaternion(st[5]), np.float64).reshape(3, 3)
        return GraspResult(pos, rot, q, contact)


def hand_pose(hit: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Hand frame for a hull hit: palm ``offset`` outside the hull, z_H = −normal (approach)."""
    return hit + offset * normal, tangent_frame(-normal)


def poke_contact(world: ObjectWorld, start: np.ndarray, direction: np.ndarray, rot: np.ndarray,
                 half_size: tuple[float, float], target_distance: float, grid: int = 17) -> float | None:
    """Travel of a gel face (centre ``start``, axes ``rot``, half sizes along x, y) moving along
    ``direction`` until its first contact with the object, by rays from a grid over the face;
    None when it reaches ``target_distance`` (the centre) and twice that without touching."""
    a = np.linspace(-half_size[0], half_size[0], grid)
    b = np.linspace(-half_size[1], half_size[1], grid)
    A, B = np.meshgrid(a, b, indexing="ij")
    origins = start + A.reshape(-1, 1) * rot[:, 0] + B.reshape(-1, 1) * rot[:, 1]
    length = 2.0 * target_distance
    frac = world.ray_test(origins, origins + length * direction)
    if frac.min() >= 1.0:
        return None
    return float(frac.min() * length)
