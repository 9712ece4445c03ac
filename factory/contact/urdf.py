"""Read a fixed-base URDF into the scene's dataclasses (factory.contact.scene.Robot).

URDF gives each joint's origin in its parent link's frame and its axis in the child's frame; the
scene wants every link's pose in the robot's model frame at q = 0 and every axis in that frame,
so the origins are composed down the tree. Collision geometry is not taken from the URDF: the
caller's `spheres` function gives each link its spheres (both simulators use only those), from
the link's URDF collision primitive (kind, size, pose) when it has one. Each revolute joint keeps
its <limit>: lower, upper and effort (the torque limit MuJoCo applies with
SimParams.actuator_force_limits).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factory.contact.scene import BoxGeom, Inertial, Joint, Link, Pose, Robot, Sphere, matrix_to_rpy, rpy_to_matrix
from factory.errors import BadConfig


@dataclass(frozen=True)
class Primitive:
    """A link's URDF collision primitive: "box" (full side lengths), "sphere" (radius) or "cylinder"."""

    kind: str
    size: tuple[float, ...]
    pose: Pose  # in the link frame


SphereFn = Callable[[str, Primitive | None], tuple[Sphere, ...]]
BoxFn = Callable[[str, Primitive | None], tuple[BoxGeom, ...]]


def no_boxes(link: str, prim: Primitive | None) -> tuple[BoxGeom, ...]:
    return ()


def _floats(text: str | None, n: int, default: float = 0.0) -> tuple[float, ...]:
    if text is None:
        return (default,) * n
    values = tuple(float(x) for x in text.split())
    if len(values) != n:
        raise BadConfig(f"expected {n} numbers, got {text!r}")
    return values


def _vec3(values) -> tuple[float, float, float]:
    a, b, c = (float(x) for x in values)
    return a, b, c


def _link_of(joint: ET.Element, role: str) -> str:
    """The `link` attribute of a joint's <parent> or <child>."""
    el = joint.find(role)
    name = None if el is None else el.get("link")
    if name is None:
        raise BadConfig(f"joint {joint.get('name')} has no <{role} link=...>")
    return name


def _origin(el: ET.Element | None) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        T[:3, :3] = rpy_to_matrix(_floats(el.get("rpy"), 3))
        T[:3, 3] = _floats(el.get("xyz"), 3)
    return T


def _inertial(link: ET.Element) -> Inertial:
    """Mass, centre of mass and principal inertia (axes from the eigenvectors of a full tensor). A
    principal moment that breaks the triangle inequality (A + B >= C, which some URDFs do and
    MuJoCo refuses) is lowered to the sum of the other two."""
    el = link.find("inertial")
    if el is None:
        return Inertial(1e-6, (0.0, 0.0, 0.0), (1e-9, 1e-9, 1e-9))
    origin = el.find("origin")
    if origin is not None and any(abs(a) > 1e-12 for a in _floats(origin.get("rpy"), 3)):
        raise BadConfig(f"link {link.get('name')}: rotated inertia frames are not supported")
    com = _vec3(_floats(origin.get("xyz"), 3)) if origin is not None else (0.0, 0.0, 0.0)
    mass_el, inertia = el.find("mass"), el.find("inertia")
    if mass_el is None or inertia is None:
        raise BadConfig(f"link {link.get('name')}: <inertial> needs <mass> and <inertia>")
    mass = float(mass_el.get("value", "0"))
    g = {k: float(inertia.get(k, "0")) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")}
    rpy = (0.0, 0.0, 0.0)
    if any(abs(g[k]) > 1e-15 for k in ("ixy", "ixz", "iyz")):  # principal axes by eigen-decomposition
        tensor = np.array(
            [[g["ixx"], g["ixy"], g["ixz"]], [g["ixy"], g["iyy"], g["iyz"]], [g["ixz"], g["iyz"], g["izz"]]]
        )
        d, V = np.linalg.eigh(tensor)
        if np.linalg.det(V) < 0:
            V[:, 0] = -V[:, 0]
        rpy = matrix_to_rpy(V)
    else:
        d = np.array([g["ixx"], g["iyy"], g["izz"]])
    for k in range(3):
        others = d[[i for i in range(3) if i != k]].sum()
        d[k] = min(d[k], others)
    return Inertial(mass, com, (float(d[0]), float(d[1]), float(d[2])), rpy)


def _primitive(link: ET.Element) -> Primitive | None:
    col = link.find("collision")
    if col is None or col.find("geometry") is None:
        return None
    geo = col.find("geometry")
    assert geo is not None
    T = _origin(col.find("origin"))
    pose = Pose(_vec3(T[:3, 3]), matrix_to_rpy(T[:3, :3]))
    for kind, attr, n in (("box", "size", 3), ("sphere", "radius", 1), ("cylinder", "radius", 1)):
        el = geo.find(kind)
        if el is not None:
            size = _floats(el.get(attr), n)
            if kind == "cylinder":
                size = (*size, float(el.get("length", "0")))
            return Primitive(kind, size, pose)
    return None


def load_robot(
    path: str | Path,
    name: str,
    base: Pose,
    spheres: SphereFn,
    kp: dict[str, float],
    friction: float = 0.5,
    boxes: BoxFn = no_boxes,
) -> Robot:
    """The robot of a fixed-base URDF; `kp` maps each revolute joint to its stiffness; `spheres`
    and `boxes` give each link its collision geometry."""
    root = ET.parse(path).getroot()
    links = {el.get("name", ""): el for el in root.findall("link")}
    joints = root.findall("joint")
    children = {_link_of(j, "child") for j in joints}
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise BadConfig(f"{path}: expected one root link, found {roots}")
    T_model = {roots[0]: np.eye(4)}
    pending, out_joints = list(joints), []
    while pending:  # in the URDF's order, each joint once its parent link is placed
        j = next((j for j in pending if _link_of(j, "parent") in T_model), None)
        if j is None:
            raise BadConfig(f"{path}: joints {[j.get('name') for j in pending]} are not connected")
        pending.remove(j)
        parent, child = _link_of(j, "parent"), _link_of(j, "child")
        T_model[child] = T_model[parent] @ _origin(j.find("origin"))
        kind = j.get("type")
        if kind == "fixed":
            out_joints.append(Joint(j.get("name", ""), parent, child, "fixed"))
            continue
        if kind != "revolute":
            raise BadConfig(f"{path}: joint {j.get('name')} is {kind!r}; only revolute and fixed are supported")
        axis_el = j.find("axis")
        axis = T_model[child][:3, :3] @ np.array(_floats(axis_el.get("xyz") if axis_el is not None else None, 3))
        lim = j.find("limit")
        if lim is None:
            raise BadConfig(f"{path}: joint {j.get('name')} has no <limit>")
        effort = float(lim.get("effort", "0"))  # N m; 0 where the URDF states none (no torque cap)
        if not effort >= 0:
            raise BadConfig(f"{path}: joint {j.get('name')} has a negative effort limit {effort}")
        out_joints.append(
            Joint(
                j.get("name", ""),
                parent,
                child,
                "revolute",
                _vec3(axis / np.linalg.norm(axis)),
                float(lim.get("lower", "0")),
                float(lim.get("upper", "0")),
                kp=kp[j.get("name", "")],
                effort=effort,
            )
        )
    out_links = []
    for lname in [roots[0], *[j.child for j in out_joints]]:
        T = T_model[lname]
        el = links[lname]
        prim = _primitive(el)
        sph = tuple(Sphere(s.center, s.radius, friction) for s in spheres(lname, prim))
        bxs = tuple(BoxGeom(b.center, b.size, friction) for b in boxes(lname, prim))
        out_links.append(Link(lname, Pose(_vec3(T[:3, 3]), matrix_to_rpy(T[:3, :3])), _inertial(el), sph, bxs))
    return Robot(name, base, tuple(out_links), tuple(out_joints))
