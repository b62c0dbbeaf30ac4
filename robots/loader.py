"""`load_robot`: URDF (by registered name or path) -> `Robot`, with fixed joints folded.

The tree must be one serial chain of revolute/continuous joints from the root link to the
end-effector link; links hanging off it by fixed joints (grippers, frames) are folded into the
body they are rigidly attached to (masses, COMs and inertias combined by the parallel-axis theorem,
transforms composed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .inertia import combine_parts, inertia_problem, rotate_inertia
from .kinematics import build_chain
from .robot import CollisionShape, Robot
from .urdf_model import UrdfModel, parse_urdf

URDF_DIR = Path(__file__).resolve().parent / "urdf"
DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


def available_robots() -> list[str]:
    """Names accepted by `load_robot`: the URDF files shipped in robots/urdf/."""
    return sorted(p.stem for p in URDF_DIR.glob("*.urdf"))


def resolve_urdf(name_or_path: str | Path) -> Path:
    """A registered robot name or a path to a .urdf file -> the file's path."""
    if isinstance(name_or_path, Path) or str(name_or_path).endswith(".urdf") or "/" in str(name_or_path):
        path = Path(name_or_path).expanduser()
        if not path.is_file():
            raise ValueError(f"URDF file {str(path)!r} does not exist")
        return path.resolve()
    if not isinstance(name_or_path, str):
        raise ValueError(f"name_or_path must be a robot name or a path, got {type(name_or_path).__name__}")
    path = URDF_DIR / f"{name_or_path}.urdf"
    if not path.is_file():
        raise ValueError(f"unknown robot {name_or_path!r}; available robots: {', '.join(available_robots())}")
    return path


def load_robot(name_or_path: str | Path, ee_link: str | None = None, gravity=DEFAULT_GRAVITY) -> Robot:
    """Load a robot by registered name ("planar3", "arm7") or URDF path.

    ee_link: the end-effector link; default the link named "ee_link", else the only leaf link.
    gravity: world gravity [3] in the base frame (URDF has no gravity element).
    """
    model = parse_urdf(resolve_urdf(name_or_path))
    g = np.asarray(gravity, dtype=np.float64)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ValueError(f"gravity must be 3 finite numbers, got {gravity!r}")
    return _build_robot(model, ee_link, g)


def _fail(model: UrdfModel, msg: str) -> ValueError:
    return ValueError(f"{model.path.name}: {msg}")


def _tree(model: UrdfModel):
    """Root link and the joint that has each link as its child."""
    parent_joint = {}
    for j in model.joints:
        if j.child in parent_joint:
            raise _fail(model, f"link '{j.child}' is the child of two joints "
                               f"('{parent_joint[j.child].name}', '{j.name}')")
        parent_joint[j.child] = j
    roots = [name for name in model.links if name not in parent_joint]
    if len(roots) != 1:
        raise _fail(model, f"expected one root link, found {roots or 'none (the joints form a cycle)'}")
    # every link must hang from the root (catches cycles among non-root links)
    for name in model.links:
        seen, cur = set(), name
        while cur in parent_joint:
            if cur in seen:
                raise _fail(model, f"link '{name}' is on a joint cycle")
            seen.add(cur)
            cur = parent_joint[cur].parent
    return roots[0], parent_joint


def _pick_ee(model: UrdfModel, ee_link: str | None) -> str:
    if ee_link is not None:
        if ee_link not in model.links:
            raise _fail(model, f"ee_link '{ee_link}' is not a link of this robot")
        return ee_link
    if "ee_link" in model.links:
        return "ee_link"
    parents = {j.parent for j in model.joints}
    leaves = [name for name in model.links if name not in parents]
    if len(leaves) != 1:
        raise _fail(model, f"cannot choose the end effector among leaf links {leaves}; pass ee_link=")
    return leaves[0]


def _build_robot(model: UrdfModel, ee_link: str | None, gravity: np.ndarray) -> Robot:
    root, parent_joint = _tree(model)
    ee = _pick_ee(model, ee_link)
    path = []  # joints from root to ee
    cur = ee
    while cur != root:
        path.append(parent_joint[cur])
        cur = parent_joint[cur].parent
    path.reverse()
    movable = [j for j in path if j.type != "fixed"]
    if not movable:
        raise _fail(model, f"no movable joint between '{root}' and the end effector '{ee}'")
    on_path = {j.name for j in movable}
    for j in model.joints:
        if j.type != "fixed" and j.name not in on_path:
            raise _fail(model, f"joint '{j.name}' is not on the chain from '{root}' to '{ee}' "
                               "(branches with movable joints are not supported)")
    index = {j.name: i for i, j in enumerate(movable)}

    # link -> (body index, pose in the body frame); body -1 is the root link
    link_frames: dict[str, tuple[int, np.ndarray]] = {root: (-1, np.eye(4))}
    joint_origin = [None] * len(movable)

    def place(link: str) -> tuple[int, np.ndarray]:
        if link not in link_frames:
            j = parent_joint[link]
            body, T_parent = place(j.parent)
            if j.type == "fixed":
                link_frames[link] = (body, T_parent @ j.origin)
            else:
                i = index[j.name]
                joint_origin[i] = T_parent @ j.origin
                link_frames[link] = (i, np.eye(4))
        return link_frames[link]

    for name in model.links:
        place(name)

    n = len(movable)
    parts: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[] for _ in range(n)]
    for name, link in model.links.items():
        if name == root:
            continue  # the root is fixed to the world: its mass never matters
        if link.inertial is None:
            raise _fail(model, f"link '{name}' has no <inertial>")
        m = link.inertial.mass
        if m == 0.0:
            if np.any(link.inertial.inertia != 0.0):
                raise _fail(model, f"link '{name}' <inertial> has zero mass but a nonzero <inertia>")
            continue
        problem = inertia_problem(link.inertial.inertia)
        if problem:
            raise _fail(model, f"link '{name}' <inertial>: {problem}")
        body, T = link_frames[name]
        if body < 0:
            continue
        T_in = T @ link.inertial.origin
        parts[body].append((m, T_in[:3, 3], rotate_inertia(link.inertial.inertia, T_in[:3, :3])))

    body_mass, body_com, body_inertia = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
    for i, p in enumerate(parts):
        if not p:
            raise _fail(model, f"the body moved by joint '{movable[i].name}' has no mass")
        m, c, I = combine_parts([x[0] for x in p], [x[1] for x in p], [x[2] for x in p])
        problem = inertia_problem(I)
        if problem:
            raise _fail(model, f"the folded body of joint '{movable[i].name}': {problem}")
        body_mass[i], body_com[i], body_inertia[i] = m, c, I

    shapes = tuple(
        CollisionShape(link=name, kind=c.kind, radius=c.radius, length=c.length, origin=c.origin)
        for name, link in model.links.items() for c in link.collisions
    )
    ee_body, ee_offset = link_frames[ee]
    assert ee_body == n - 1, "the ee link hangs from the last movable joint by construction"
    joint_names = tuple(j.name for j in movable)
    chain = build_chain(model, ee, joint_names, root)
    return Robot(
        name=model.name,
        urdf_path=model.path,
        base_link=root,
        ee_link=ee,
        joint_names=joint_names,
        body_names=tuple(j.child for j in movable),
        joint_origin=np.stack(joint_origin),
        joint_axis=np.stack([j.axis for j in movable]),
        body_mass=body_mass,
        body_com=body_com,
        body_inertia=body_inertia,
        ee_offset=ee_offset,
        joint_lower=np.array([j.lower for j in movable]),
        joint_upper=np.array([j.upper for j in movable]),
        velocity_limit=np.array([j.velocity for j in movable]),
        torque_limit_np=np.array([j.effort for j in movable]),
        joint_damping_np=np.array([j.damping for j in movable]),
        gravity=gravity.copy(),
        collision_shapes=shapes,
        link_frames=link_frames,
        chain=chain,
    )
