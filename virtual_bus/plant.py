"""The rigid-body arm in pybullet: the ONLY module of the project that imports pybullet.

Each module contributes two joints: its motor rotor (a body of its own, so the rotor of
motor 2 rides on link 1 and the interconnection coupling of eq. 23 arises from the
multibody dynamics) and its link. Every call goes to this plant's own physicsClientId in
DIRECT mode, so several plants can live in one process. The rotor joints carry a
zero-velocity motor whose force limit is the friction/brake stick limit: pybullet's
constraint solver then gives true stick-slip (held exactly while the other torques stay
below the limit, opposing with exactly the limit while sliding), alongside TORQUE_CONTROL,
which pybullet applies as an external joint torque on the same joint.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet as pb

# pybullet's per-joint state: (position, velocity, reaction wrench (6), constraint-motor torque)
JointState = tuple[float, float, tuple[float, ...], float]


class Plant:
    """pybullet multibody with fixed base; joints ordered (rotor_1, link_1, rotor_2, link_2, ...)."""

    def __init__(
        self,
        urdf_path: Path,
        joints: Sequence[tuple[str, str]],
        *,
        step_s: float,
        gravity_m_s2: float,
        rotor_inertia_kg_m2: Sequence[float],
        solver_iterations: int = 50,
        max_joint_velocity_rad_s: float = 1e4,
    ) -> None:
        """`joints`: (rotor joint name, link joint name) per module, base to tip."""
        if not urdf_path.is_file():
            raise FileNotFoundError(f"URDF {urdf_path} not found")
        self.step_s = step_s
        self.n_joints = len(joints)
        cid = pb.connect(pb.DIRECT)
        if cid < 0:
            raise RuntimeError("pybullet DIRECT connection failed")
        self._cid = cid
        try:
            pb.resetSimulation(physicsClientId=cid)
            pb.setGravity(0.0, 0.0, -gravity_m_s2, physicsClientId=cid)
            pb.setPhysicsEngineParameter(
                fixedTimeStep=step_s,
                numSubSteps=0,
                numSolverIterations=solver_iterations,
                deterministicOverlappingPairs=1,
                physicsClientId=cid,
            )
            body = pb.loadURDF(
                str(urdf_path),
                useFixedBase=True,
                flags=pb.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
            self._body = body
            by_name = {
                pb.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
                for j in range(pb.getNumJoints(body, physicsClientId=cid))
            }
            order: list[int] = []
            for rotor, link in joints:
                for name in (rotor, link):
                    if name not in by_name:
                        raise ValueError(
                            f"URDF {urdf_path.name} has no joint {name!r} (has {sorted(by_name)})"
                        )
                    order.append(by_name[name])
            self._order = order
            self._rotors = order[0::2]
            self._links = order[1::2]
            for j in range(-1, pb.getNumJoints(body, physicsClientId=cid)):
                pb.changeDynamics(
                    body,
                    j,
                    linearDamping=0.0,
                    angularDamping=0.0,
                    jointDamping=0.0,
                    maxJointVelocity=max_joint_velocity_rad_s,
                    physicsClientId=cid,
                )
            for j, inertia in zip(self._rotors, rotor_inertia_kg_m2, strict=True):
                # The truth's rotor inertia wins over the URDF's (axis is the URDF's y).
                ixx, _, izz = pb.getDynamicsInfo(body, j, physicsClientId=cid)[2]
                pb.changeDynamics(body, j, localInertiaDiagonal=(ixx, inertia, izz), physicsClientId=cid)
            # Default joint motors off: zero-force velocity motors everywhere.
            pb.setJointMotorControlArray(
                body,
                order,
                pb.VELOCITY_CONTROL,
                targetVelocities=[0.0] * len(order),
                forces=[0.0] * len(order),
                physicsClientId=cid,
            )
        except Exception:
            pb.disconnect(physicsClientId=cid)
            raise
        self._limits = [0.0] * self.n_joints
        self._zeros = [0.0] * self.n_joints
        self._closed = False

    def reset(self, theta_m_rad: Sequence[float], q_rad: Sequence[float]) -> None:
        """Place every joint at rest at the given angles."""
        cid, body = self._cid, self._body
        for j, th in zip(self._rotors, theta_m_rad, strict=True):
            pb.resetJointState(body, j, float(th), 0.0, physicsClientId=cid)
        for j, q in zip(self._links, q_rad, strict=True):
            pb.resetJointState(body, j, float(q), 0.0, physicsClientId=cid)

    def states(self) -> Sequence[JointState]:
        """pybullet joint states in (rotor_1, link_1, ...) order; [3] = constraint-motor torque."""
        out: Sequence[JointState] = pb.getJointStates(self._body, self._order, physicsClientId=self._cid)
        return out

    def step(self, torques: list[float], rotor_limits: list[float]) -> Sequence[JointState]:
        """One physics step with joint torques (rotor_1, link_1, ...) and rotor stick limits.

        The limits are re-sent only when they change (at rest they are constant).
        """
        cid, body = self._cid, self._body
        if rotor_limits != self._limits:
            self._limits = rotor_limits
            pb.setJointMotorControlArray(
                body,
                self._rotors,
                pb.VELOCITY_CONTROL,
                targetVelocities=self._zeros,
                forces=rotor_limits,
                physicsClientId=cid,
            )
        pb.setJointMotorControlArray(
            body, self._order, pb.TORQUE_CONTROL, forces=torques, physicsClientId=cid
        )
        pb.stepSimulation(physicsClientId=cid)
        out: Sequence[JointState] = pb.getJointStates(body, self._order, physicsClientId=cid)
        return out

    def mechanical_energy_j(self) -> float:
        """Kinetic (all bodies incl. rotors) + gravitational potential energy, from link states."""
        cid, body = self._cid, self._body
        g = -pb.getPhysicsEngineParameters(physicsClientId=cid)["gravityAccelerationZ"]
        energy = 0.0
        n = pb.getNumJoints(body, physicsClientId=cid)
        states = pb.getLinkStates(body, list(range(n)), computeLinkVelocity=1, physicsClientId=cid)
        for j, st in enumerate(states):
            mass, _, inertia = pb.getDynamicsInfo(body, j, physicsClientId=cid)[:3]
            rot = np.array(pb.getMatrixFromQuaternion(st[1]), dtype=float).reshape(3, 3)
            v = np.asarray(st[6], dtype=float)
            w = rot.T @ np.asarray(st[7], dtype=float)  # angular velocity in the inertial frame
            energy += 0.5 * mass * float(v @ v) + 0.5 * float(np.dot(np.asarray(inertia) * w, w))
            energy += mass * g * st[0][2]
        return energy

    def mass_matrix(self) -> list[list[float]]:
        """Joint-space mass matrix in (rotor_1, link_1, ...) order (kg m^2)."""
        cid, body = self._cid, self._body
        n = pb.getNumJoints(body, physicsClientId=cid)
        pos = [0.0] * n
        for j, s in zip(self._order, pb.getJointStates(body, self._order, physicsClientId=cid), strict=True):
            pos[j] = s[0]
        m = pb.calculateMassMatrix(body, pos, physicsClientId=cid)
        return [[float(m[a][b]) for b in self._order] for a in self._order]

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            pb.disconnect(physicsClientId=self._cid)

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            with contextlib.suppress(Exception):  # interpreter shutdown: pybullet may be gone
                self.close()
