"""Parse a URDF file (xml.etree) into plain float64 records; no folding, no kinematics.

Every error is a ValueError that names the file and the offending element, e.g.
``arm7.urdf: link 'forearm' has no <inertial>``.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .transforms import make_transform

_JOINT_TYPES = ("revolute", "continuous", "fixed", "prismatic", "floating", "planar")
_SUPPORTED_JOINT_TYPES = ("revolute", "continuous", "fixed")


@dataclass(frozen=True)
class UrdfInertial:
    mass: float
    origin: np.ndarray  # [4, 4] inertial frame in the link frame
    inertia: np.ndarray  # [3, 3] about the COM, in the inertial frame


@dataclass(frozen=True)
class UrdfCollision:
    kind: str  # "cylinder" or "capsule"
    radius: float
    length: float
    origin: np.ndarray  # [4, 4] in the link frame


@dataclass(frozen=True)
class UrdfLink:
    name: str
    inertial: UrdfInertial | None
    collisions: tuple[UrdfCollision, ...] = ()


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray  # [4, 4] child frame in the parent link frame at q = 0
    axis: np.ndarray  # [3] unit vector in the joint (child) frame
    lower: float
    upper: float
    effort: float
    velocity: float
    damping: float


@dataclass(frozen=True)
class UrdfModel:
    name: str
    path: Path
    links: dict[str, UrdfLink]
    joints: tuple[UrdfJoint, ...]
    text: str = field(repr=False, default="")


class _Ctx:
    """Carries the file name so every error message can name it."""

    def __init__(self, path: Path):
        self.fname = path.name

    def fail(self, msg: str) -> ValueError:
        return ValueError(f"{self.fname}: {msg}")

    def floats(self, elem: ET.Element, attr: str, n: int, where: str, default: str | None = None):
        raw = elem.get(attr, default)
        if raw is None:
            raise self.fail(f"{where} is missing attribute '{attr}'")
        try:
            vals = [float(v) for v in raw.split()]
        except ValueError:
            raise self.fail(f"{where} attribute '{attr}'={raw!r} is not a list of numbers") from None
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise self.fail(f"{where} attribute '{attr}'={raw!r}: expected {n} finite numbers")
        return vals

    def scalar(self, elem: ET.Element, attr: str, where: str, default: str | None = None) -> float:
        return self.floats(elem, attr, 1, where, default)[0]


def _origin(ctx: _Ctx, parent: ET.Element, where: str) -> np.ndarray:
    o = parent.find("origin")
    if o is None:
        return np.eye(4)
    xyz = ctx.floats(o, "xyz", 3, f"{where} <origin>", "0 0 0")
    rpy = ctx.floats(o, "rpy", 3, f"{where} <origin>", "0 0 0")
    return make_transform(xyz, rpy)


def _inertial(ctx: _Ctx, link: ET.Element, lname: str) -> UrdfInertial | None:
    el = link.find("inertial")
    if el is None:
        return None
    where = f"link '{lname}' <inertial>"
    m_el = el.find("mass")
    if m_el is None:
        raise ctx.fail(f"{where} has no <mass>")
    mass = ctx.scalar(m_el, "value", f"{where} <mass>")
    if mass < 0:
        raise ctx.fail(f"{where} <mass> value={mass} must be >= 0")
    i_el = el.find("inertia")
    if i_el is None:
        raise ctx.fail(f"{where} has no <inertia>")
    ixx, ixy, ixz, iyy, iyz, izz = (
        ctx.scalar(i_el, a, f"{where} <inertia>")  # URDF requires all six
        for a in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    )
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    return UrdfInertial(mass=mass, origin=_origin(ctx, el, where), inertia=inertia)


def _collisions(ctx: _Ctx, link: ET.Element, lname: str) -> tuple[UrdfCollision, ...]:
    out = []
    for k, c in enumerate(link.findall("collision")):
        where = f"link '{lname}' <collision> #{k}"
        geom = c.find("geometry")
        if geom is None or len(geom) != 1:
            raise ctx.fail(f"{where} needs exactly one shape inside <geometry>")
        shape = geom[0]
        if shape.tag not in ("cylinder", "capsule"):
            raise ctx.fail(f"{where} has <{shape.tag}>; only <cylinder> and <capsule> are supported")
        radius = ctx.scalar(shape, "radius", f"{where} <{shape.tag}>")
        length = ctx.scalar(shape, "length", f"{where} <{shape.tag}>")
        if radius <= 0 or length < 0:
            raise ctx.fail(f"{where} <{shape.tag}> needs radius > 0 and length >= 0")
        out.append(UrdfCollision(shape.tag, radius, length, _origin(ctx, c, where)))
    return tuple(out)


def _joint(ctx: _Ctx, j: ET.Element, links: dict[str, UrdfLink]) -> UrdfJoint:
    name = j.get("name")
    if not name:
        raise ctx.fail("a <joint> has no name")
    where = f"joint '{name}'"
    jtype = j.get("type")
    if jtype not in _JOINT_TYPES:
        raise ctx.fail(f"{where} has type={jtype!r}; expected one of {_JOINT_TYPES}")
    if jtype not in _SUPPORTED_JOINT_TYPES:
        raise ctx.fail(f"{where} has type {jtype!r}; only revolute, continuous and fixed are supported")
    ends = {}
    for tag in ("parent", "child"):
        el = j.find(tag)
        if el is None or not el.get("link"):
            raise ctx.fail(f"{where} has no <{tag} link=...>")
        if el.get("link") not in links:
            raise ctx.fail(f"{where} <{tag}> names unknown link '{el.get('link')}'")
        ends[tag] = el.get("link")
    axis = np.array([1.0, 0.0, 0.0])
    lower, upper, effort, velocity, damping = -math.inf, math.inf, math.inf, math.inf, 0.0
    if jtype != "fixed":
        a_el = j.find("axis")
        if a_el is not None:
            axis = np.array(ctx.floats(a_el, "xyz", 3, f"{where} <axis>"))
        norm = float(np.linalg.norm(axis))
        if norm < 1e-12:
            raise ctx.fail(f"{where} <axis> must be a nonzero vector")
        axis = axis / norm
        lim = j.find("limit")
        if lim is None:
            raise ctx.fail(f"{where} has no <limit> (effort and velocity are required)")
        effort = ctx.scalar(lim, "effort", f"{where} <limit>")
        velocity = ctx.scalar(lim, "velocity", f"{where} <limit>")
        if effort <= 0 or velocity <= 0:
            raise ctx.fail(f"{where} <limit> effort and velocity must be > 0")
        if jtype == "revolute":
            lower = ctx.scalar(lim, "lower", f"{where} <limit>", "0")
            upper = ctx.scalar(lim, "upper", f"{where} <limit>", "0")
            if not lower < upper:
                raise ctx.fail(f"{where} <limit> needs lower < upper, got {lower}, {upper}")
        dyn = j.find("dynamics")
        if dyn is not None:
            damping = ctx.scalar(dyn, "damping", f"{where} <dynamics>", "0")
            if damping < 0:
                raise ctx.fail(f"{where} <dynamics> damping must be >= 0")
    return UrdfJoint(name, jtype, ends["parent"], ends["child"], _origin(ctx, j, where), axis,
                     lower, upper, effort, velocity, damping)


def parse_urdf(path: str | Path) -> UrdfModel:
    """Read and check one URDF file. Raises ValueError naming the file and element."""
    path = Path(path)
    ctx = _Ctx(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read URDF file ({e.strerror})") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise ctx.fail(f"malformed XML ({e})") from None
    if root.tag != "robot":
        raise ctx.fail(f"root element is <{root.tag}>, expected <robot>")
    links: dict[str, UrdfLink] = {}
    for el in root.findall("link"):
        lname = el.get("name")
        if not lname:
            raise ctx.fail("a <link> has no name")
        if lname in links:
            raise ctx.fail(f"link '{lname}' is defined twice")
        links[lname] = UrdfLink(lname, _inertial(ctx, el, lname), _collisions(ctx, el, lname))
    if not links:
        raise ctx.fail("<robot> has no <link>")
    joints = tuple(_joint(ctx, j, links) for j in root.findall("joint"))
    if len({j.name for j in joints}) != len(joints):
        raise ctx.fail("two <joint> elements share a name")
    return UrdfModel(root.get("name") or path.stem, path, links, joints, text)
