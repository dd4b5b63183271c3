"""Forward kinematics of a URDF revolute chain, vectorised over samples, for the 3D arm view.

WHY our own parser: the dashboard only needs the joint frames of one chain to draw a stick
figure from telemetry angles; xml.etree keeps that dependency-free and works for any URDF tree
(fixed, revolute, continuous and prismatic joints). Joints are matched to telemetry by name;
URDF joints that telemetry does not carry (e.g. motor rotors) stay at zero.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
MOVABLE = frozenset({"revolute", "continuous", "prismatic"})


class UrdfError(ValueError):
    """The URDF cannot be used to draw the arm (malformed, or no chain through the named joints)."""


@dataclass(frozen=True, slots=True)
class UrdfJoint:
    name: str
    kind: str  # revolute | continuous | prismatic | fixed | ...
    parent: str
    child: str
    origin: F64  # (4, 4) parent link frame -> joint frame at q = 0
    axis: F64  # (3,) unit axis in the joint frame


def _vec(text: str | None, default: tuple[float, float, float]) -> F64:
    if text is None:
        return np.array(default, dtype=np.float64)
    parts = text.split()
    if len(parts) != 3:
        raise UrdfError(f"expected 3 numbers, got {text!r}")
    return np.array([float(p) for p in parts], dtype=np.float64)


def rpy_matrix(rpy: F64) -> F64:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


def _origin(elem: ET.Element | None) -> F64:
    t = np.eye(4)
    if elem is not None:
        t[:3, :3] = rpy_matrix(_vec(elem.get("rpy"), (0.0, 0.0, 0.0)))
        t[:3, 3] = _vec(elem.get("xyz"), (0.0, 0.0, 0.0))
    return t


def _axis_rotations(axis: F64, q_rad: F64) -> F64:
    """Rodrigues for a batch of angles about one unit axis: (N,) -> (N, 4, 4)."""
    n = q_rad.shape[0]
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s = np.sin(q_rad)[:, None, None]
    c = np.cos(q_rad)[:, None, None]
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = np.eye(3) + s * k + (1.0 - c) * (k @ k)
    return out


def _tip_offset(link: ET.Element) -> F64:
    """The link point farthest from its frame among its visuals (cylinder ends count): the tool tip."""
    best = np.zeros(3)
    for visual in link.findall("visual"):
        o = _origin(visual.find("origin"))
        candidates = [o[:3, 3]]
        cyl = visual.find("geometry/cylinder")
        if cyl is not None:
            half = 0.5 * float(cyl.get("length", "0"))
            candidates += [o[:3, 3] + half * o[:3, 2], o[:3, 3] - half * o[:3, 2]]
        for c in candidates:
            if float(np.linalg.norm(c)) > float(np.linalg.norm(best)) + 1e-12:
                best = c
    return best


class ArmModel:
    """The chain from the URDF root to the link moved by the last telemetry joint, plus its tip."""

    def __init__(self, urdf_text: str, joint_names: Sequence[str]) -> None:
        try:
            root = ET.fromstring(urdf_text)
        except ET.ParseError as exc:
            raise UrdfError(f"URDF is not XML: {exc}") from exc
        links = {ln.get("name", ""): ln for ln in root.findall("link")}
        joints: dict[str, UrdfJoint] = {}
        for j in root.findall("joint"):
            parent, child = j.find("parent"), j.find("child")
            if parent is None or child is None:
                raise UrdfError(f"joint {j.get('name')!r} lacks parent/child")
            axis_elem = j.find("axis")
            axis = _vec(axis_elem.get("xyz") if axis_elem is not None else None, (1.0, 0.0, 0.0))
            norm = float(np.linalg.norm(axis))
            if norm == 0.0:
                raise UrdfError(f"joint {j.get('name')!r} has a zero axis")
            joints[j.get("name", "")] = UrdfJoint(
                name=j.get("name", ""),
                kind=j.get("type", "fixed"),
                parent=parent.get("link", ""),
                child=child.get("link", ""),
                origin=_origin(j.find("origin")),
                axis=axis / norm,
            )
        by_child = {j.child: j for j in joints.values()}
        self.joint_names = tuple(joint_names)
        named = [joints[n] for n in self.joint_names if n in joints and joints[n].kind in MOVABLE]
        if not named:
            raise UrdfError(f"URDF has no movable joint named any of {list(self.joint_names)}")

        def path_to(link: str) -> list[UrdfJoint]:
            path: list[UrdfJoint] = []
            while link in by_child:
                path.append(by_child[link])
                link = by_child[link].parent
                if len(path) > len(joints):
                    raise UrdfError("URDF joint graph has a cycle")
            return path[::-1]

        # The deepest named joint ends the drawn chain; every named joint must lie on its path.
        end = max(named, key=lambda j: len(path_to(j.child)))
        self.chain: tuple[UrdfJoint, ...] = tuple(path_to(end.child))
        on_chain = {j.name for j in self.chain}
        off = [j.name for j in named if j.name not in on_chain]
        if off:
            raise UrdfError(f"joints {off} are not on one serial chain with {end.name!r}")
        end_link = links.get(end.child)
        self.tip_offset = _tip_offset(end_link) if end_link is not None else np.zeros(3)
        self._index = {n: i for i, n in enumerate(self.joint_names)}

    @classmethod
    def from_file(cls, path: str | Path, joint_names: Sequence[str]) -> ArmModel:
        return cls(Path(path).read_text(encoding="utf-8"), joint_names)

    @property
    def n_points(self) -> int:
        """Points per stick figure: root, each joint with a non-zero offset, and the tip."""
        return 1 + sum(1 for j in self.chain if np.any(j.origin[:3, 3] != 0.0)) + 1

    def points(self, q_rad: F64) -> F64:
        """Joint angles (N, J) in telemetry order -> stick-figure points (N, n_points, 3) in metres."""
        q = np.atleast_2d(np.asarray(q_rad, dtype=np.float64))
        n = q.shape[0]
        t = np.tile(np.eye(4), (n, 1, 1))
        pts = [t[:, :3, 3].copy()]
        for j in self.chain:
            t = t @ j.origin
            if np.any(j.origin[:3, 3] != 0.0):
                pts.append(t[:, :3, 3].copy())
            i = self._index.get(j.name)
            if i is None or j.kind not in MOVABLE:
                continue
            if j.kind == "prismatic":
                shift = np.tile(np.eye(4), (n, 1, 1))
                shift[:, :3, 3] = q[:, i, None] * j.axis
                t = t @ shift
            else:
                t = t @ _axis_rotations(j.axis, q[:, i])
        tip = t[:, :3, :3] @ self.tip_offset + t[:, :3, 3]
        pts.append(tip)
        return np.stack(pts, axis=1)
