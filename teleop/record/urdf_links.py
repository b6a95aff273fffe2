"""A URDF's joints and links, and every joint's transform parent link -> child link from q, in bulk (the
MCAP sink's /tf and /tf_static).

    urdf_joints(text)         [(joint name, type, parent link, child link)], in file order
    urdf_root_link(text)      the link that is no joint's child (the frame of the logged poses)
    links = LinkTransforms(robot, text); t, quat = links.compute(q)   # (n, m, 3), (n, m, 4) xyzw, w >= 0
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import numpy.random  # noqa: F401 (LinkTransforms' check; numpy imports it lazily, in the middle of the work)
import pinocchio as pin

from teleop.pose import quat_mul
from teleop.robot import Robot


def _se3_quat(M: pin.SE3) -> np.ndarray:
    c = pin.Quaternion(M.rotation).coeffs()  # x, y, z, w
    return np.array(c, float)


def urdf_joints(urdf_text: str) -> list[tuple[str, str, str, str]]:
    """(joint name, type, parent link, child link) for every URDF joint, in file order."""
    root = ET.fromstring(urdf_text)
    out = []
    for j in root.iter("joint"):
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None:
            continue
        out.append((j.get("name"), j.get("type"), p.get("link"), c.get("link")))
    return out


def urdf_root_link(urdf_text: str) -> str:
    root = ET.fromstring(urdf_text)
    links = [lk.get("name") for lk in root.iter("link")]
    children = {c for _, _, _, c in urdf_joints(urdf_text)}
    roots = [lk for lk in links if lk not in children]
    return roots[0] if roots else (links[0] if links else "world")


class LinkTransforms:
    """Every URDF joint's transform T_parent_child (parent link -> child link), from q, in bulk.

    Moving joints (those of the Robot's model) give T = A · X(q_j) · B with constants A, B read from
    Pinocchio (the parent link's and child link's placements about the joints, and the joint placement)
    and X the joint motion about/along its axis; evaluated for a batch with numpy and checked against
    Pinocchio's forward kinematics at construction. Fixed joints and the joints the Robot froze are
    constant: `static` (from Pinocchio's kinematics at the neutral q).
    """

    def __init__(self, robot: Robot, urdf_text: str):
        model, data = robot.model, robot.model.createData()
        self.robot = robot
        moving_names = set(robot.joint_names)
        body = {}
        for link in {x for _, _, p, c in urdf_joints(urdf_text) for x in (p, c)}:
            if model.existFrame(link, pin.FrameType.BODY):
                body[link] = model.getFrameId(link, pin.FrameType.BODY)
        q_ref = robot.neutral()
        pin.framesForwardKinematics(model, data, q_ref)
        self.edges: list[tuple[str, str]] = []
        self.joint_names: list[str] = []
        self.static_edges: list[tuple[str, str]] = []
        self.static_joint_names: list[str] = []
        st_t, st_q = [], []
        A_R, A_t, A_q, B_t, B_q, axes, kinds, iqs = [], [], [], [], [], [], [], []
        for name, jtype, parent, child in urdf_joints(urdf_text):
            if parent not in body or child not in body:
                continue  # a link Pinocchio dropped (should not happen with URDFs it loads)
            fp, fc = model.frames[body[parent]], model.frames[body[child]]
            jid = model.getJointId(name) if model.existJointName(name) else model.njoints
            if name in moving_names and jid < model.njoints and jtype != "fixed":
                jm = model.joints[jid]
                if fc.parentJoint != jid or fp.parentJoint != model.parents[jid]:
                    raise ValueError(f"joint {name!r}: unexpected frame tree in the Pinocchio model")
                A = fp.placement.inverse() * model.jointPlacements[jid]
                B = fc.placement
                short = jm.shortname()
                kind = "P" if short.startswith("JointModelP") else ("U" if jm.nq == 2 else "R")
                theta0 = 0.7
                q = q_ref.copy()
                if kind == "U":
                    q[jm.idx_q:jm.idx_q + 2] = (math.cos(theta0), math.sin(theta0))
                else:
                    q[jm.idx_q] = theta0
                pin.forwardKinematics(model, data, q)
                X = model.jointPlacements[jid].inverse() * data.liMi[jid]
                axis = (X.translation if kind == "P" else pin.log3(X.rotation)) / theta0
                self.edges.append((parent, child))
                self.joint_names.append(name)
                A_R.append(A.rotation)
                A_t.append(A.translation)
                A_q.append(_se3_quat(A))
                B_t.append(B.translation)
                B_q.append(_se3_quat(B))
                axes.append(axis / np.linalg.norm(axis))
                kinds.append(kind)
                iqs.append(jm.idx_q)
            else:
                pin.framesForwardKinematics(model, data, q_ref)
                T = data.oMf[body[parent]].inverse() * data.oMf[body[child]]
                self.static_edges.append((parent, child))
                self.static_joint_names.append(name)
                st_t.append(T.translation.copy())
                st_q.append(_canon(_se3_quat(T)))
        m = len(self.edges)
        self.A_R = np.array(A_R).reshape(m, 3, 3)
        self.A_t, self.A_q = np.array(A_t).reshape(m, 3), np.array(A_q).reshape(m, 4)
        self.B_t, self.B_q = np.array(B_t).reshape(m, 3), np.array(B_q).reshape(m, 4)
        self.axes = np.array(axes).reshape(m, 3)
        self.kinds = np.array(kinds)
        self.iq = np.array(iqs, int)
        self.static_t = np.array(st_t).reshape(-1, 3)
        self.static_q = np.array(st_q).reshape(-1, 4)
        self._check(model)

    def angles(self, q: np.ndarray) -> np.ndarray:
        """(n, m) joint coordinate of each moving edge: angle (rad) or displacement (m)."""
        th = q[:, self.iq]
        u = np.flatnonzero(self.kinds == "U")
        if len(u):
            th[:, u] = np.arctan2(q[:, self.iq[u] + 1], q[:, self.iq[u]])
        return th

    def compute(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q (n, nq) -> translations (n, m, 3) and rotations (n, m, 4, xyzw with w >= 0)."""
        q = np.asarray(q, float).reshape(-1, self.robot.nq)
        th = self.angles(q)                                    # (n, m)
        rev = (self.kinds != "P")[None, :]
        ang = np.where(rev, th, 0.0)
        k = self.axes[None]                                    # (1, m, 3)
        s, c = np.sin(ang)[..., None], np.cos(ang)[..., None]
        qx = np.concatenate([k * np.sin(ang / 2)[..., None], np.cos(ang / 2)[..., None]], axis=-1)
        v = np.broadcast_to(self.B_t, th.shape + (3,))
        kv = np.cross(np.broadcast_to(k, v.shape), v)
        kd = np.sum(k * v, axis=-1, keepdims=True)
        rv = v * c + kv * s + k * kd * (1.0 - c)               # R_X t_B (Rodrigues)
        rv = rv + np.where(rev, 0.0, th)[..., None] * k        # prismatic displacement
        t = self.A_t[None] + np.einsum("mij,nmj->nmi", self.A_R, rv)
        quat = quat_mul(quat_mul(np.broadcast_to(self.A_q, qx.shape), qx),
                         np.broadcast_to(self.B_q, qx.shape))
        return t, _canon(quat)

    def _check(self, model: pin.Model) -> None:
        if not self.edges:
            return
        data = model.createData()
        rng = np.random.default_rng(0)
        body = {lk: model.getFrameId(lk, pin.FrameType.BODY) for e in self.edges for lk in e}
        qs = np.array([self.robot.random_q(rng) for _ in range(3)])
        t, quat = self.compute(qs)
        for i, q in enumerate(qs):
            pin.framesForwardKinematics(model, data, q)
            for e, (parent, child) in enumerate(self.edges):
                T = data.oMf[body[parent]].inverse() * data.oMf[body[child]]
                R = pin.Quaternion(quat[i, e, 3], *quat[i, e, :3]).toRotationMatrix()
                if not (np.allclose(T.translation, t[i, e], atol=1e-9) and np.allclose(T.rotation, R, atol=1e-9)):
                    raise ValueError(f"link transform {parent}->{child}: bulk kinematics disagree with Pinocchio")


def _canon(q: np.ndarray) -> np.ndarray:
    """Quaternions with w >= 0 (q and -q are the same rotation; this makes the log deterministic)."""
    return np.where(q[..., 3:4] < 0, -q, q)
