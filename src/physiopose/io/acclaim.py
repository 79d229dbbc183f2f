"""Acclaim ASF/AMC motion capture (the CMU Graphics Lab Motion Capture Database's own format): joint positions.

An ``.asf`` file is a person's skeleton: per bone a unit ``direction`` and a ``length`` in the rest pose, an
``axis`` (the bone's local frame as XYZ Euler angles, degrees) and its degrees of freedom (``dof rx ry rz``, a
subset); the ``:hierarchy`` section names each bone's children, from ``root``. An ``.amc`` file is a motion: per
frame, the root's translation and rotation and every moving bone's angles (degrees, in the ``dof`` order).

Forward kinematics (the ASF/AMC specification, Acclaim 1.10): with ``C`` the rotation of a bone's ``axis``
(``C = Rz(a_z)·Ry(a_y)·Rx(a_x)``) and ``M`` that of its frame's angles (``M = Rz(r_z)·Ry(r_y)·Rx(r_x)``, absent
degrees of freedom 0),

    L_bone = L_parent · C · M · C⁻¹,        end_bone = end_parent + length · L_bone · direction,

from the root, whose ``L`` is its own ``C·M·C⁻¹`` (``C`` from ``:root``'s ``orientation``) and whose end is its
translation. A bone's *end* is where its children start: a knee is the end of the femur, an ankle the end of the
tibia, a shoulder the end of the clavicle. Lengths and translations are in the file's unit,
``:units length`` being the factor that makes them inches (CMU: 0.45, so ``1 / 0.45`` inches per unit).

No maintained Python library reads ASF/AMC with its kinematics (PyAsfAmc 0.0.2 parses without them and is
unmaintained), hence this module; it is vectorised over frames (SciPy's rotations).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ._common import PathLike

INCH_M = 0.0254
_AXES = ("rx", "ry", "rz")


@dataclass
class AsfBone:
    name: str
    direction: np.ndarray
    """(3,) unit vector, rest pose, skeleton frame."""
    length: float
    """In the file's unit."""
    axis_deg: np.ndarray
    """(3,) XYZ Euler angles of the bone's local frame, degrees."""
    dof: tuple[str, ...]
    """The moving axes, in the AMC's value order (a subset of rx, ry, rz)."""


@dataclass
class AsfSkeleton:
    bones: dict[str, AsfBone]
    children: dict[str, list[str]]
    """``:hierarchy``: bone (or ``root``) → its children."""
    root_order: tuple[str, ...]
    """``:root order``: the AMC root line's channels, e.g. ``(tx, ty, tz, rx, ry, rz)``."""
    root_orientation_deg: np.ndarray
    metres_per_unit: float
    order: list[str] = field(default_factory=list)
    """Bones parents-first (filled from the hierarchy)."""
    parent: dict[str, str] = field(default_factory=dict)


def _sections(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith(":"):
            key, _, rest = line[1:].partition(" ")
            current = key.lower()
            out[current] = [rest.strip()] if rest.strip() else []
        elif current is not None:
            out[current].append(line)
    return out


def _length_factor(p: Path, lines: list[str]) -> float:
    factor = 1.0
    for line in lines:
        parts = line.split()
        if parts[0].lower() == "length":
            factor = float(parts[1])
        if parts[0].lower() == "angle" and parts[1].lower() not in ("deg", "degrees"):
            raise ValueError(f"{p}: angles in {parts[1]!r}; only degrees are supported")
    return factor


def _root(p: Path, lines: list[str]) -> tuple[tuple[str, ...], np.ndarray]:
    order: tuple[str, ...] = ()
    orientation = np.zeros(3)
    for line in lines:
        parts = line.split()
        if parts[0].lower() == "order":
            order = tuple(x.lower() for x in parts[1:])
        elif parts[0].lower() == "orientation":
            orientation = np.array([float(x) for x in parts[1:4]])
    if not order:
        raise ValueError(f"{p}: :root has no order line")
    return order, orientation


def _bone(p: Path, fields: dict[str, list[str]]) -> AsfBone:
    try:
        name = fields["name"][0]
        bone = AsfBone(
            name,
            np.array([float(x) for x in fields["direction"][:3]]),
            float(fields["length"][0]),
            np.array([float(x) for x in fields["axis"][:3]]),
            tuple(x.lower() for x in fields.get("dof", [])),
        )
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{p}: a bone without a valid name/direction/length/axis ({exc})") from exc
    if not set(bone.dof) <= set(_AXES):
        raise ValueError(f"{p}: bone {name!r} has degrees of freedom {bone.dof}; only rotations are supported")
    if fields["axis"][3:4] not in (["XYZ"], []):
        raise ValueError(f"{p}: bone {name!r}'s axis order {fields['axis'][3]!r}; only XYZ is supported")
    return bone


def _bones(p: Path, lines: list[str]) -> dict[str, AsfBone]:
    bones: dict[str, AsfBone] = {}
    fields: dict[str, list[str]] = {}
    for line in lines:
        key, *rest = line.split()
        key = key.lower()
        if key == "begin":
            fields = {}
        elif key == "end":
            bone = _bone(p, fields)
            bones[bone.name] = bone
        elif key != "limits" and not key.startswith("("):  # limits and their continuation lines are not needed
            fields[key] = rest
    return bones


def read_asf(path: PathLike) -> AsfSkeleton:
    """An ``.asf`` skeleton (see the module docstring); malformed files are refused with the reason."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"ASF file not found: {p}")
    sec = _sections(p.read_text(encoding="latin-1"))
    for key in ("root", "bonedata", "hierarchy"):
        if key not in sec:
            raise ValueError(f"{p}: no :{key} section (not an Acclaim ASF file)")
    bones = _bones(p, sec["bonedata"])
    children: dict[str, list[str]] = {}
    for line in sec["hierarchy"]:
        parts = line.split()
        if parts[0].lower() not in ("begin", "end"):
            children[parts[0]] = parts[1:]
    order, orientation = _root(p, sec["root"])
    skel = AsfSkeleton(bones, children, order, orientation, INCH_M / _length_factor(p, sec.get("units", [])))
    stack = [("root", c) for c in reversed(children.get("root", []))]
    while stack:  # parents first
        parent, b = stack.pop()
        if b not in bones:
            raise ValueError(f"{p}: the hierarchy names bone {b!r}, which :bonedata does not define")
        skel.order.append(b)
        skel.parent[b] = parent
        stack.extend((b, c) for c in reversed(children.get(b, [])))
    return skel


_FRAME = re.compile(r"^\d+$")


def read_amc(path: PathLike, skeleton: AsfSkeleton) -> dict[str, np.ndarray]:
    """An ``.amc`` motion: bone (and ``root``) → ``(T, n_values)`` of its frames' values, in the file's order."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"AMC file not found: {p}")
    rows: dict[str, list[list[float]]] = {}
    n = 0
    for lineno, raw in enumerate(p.read_text(encoding="latin-1").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ":")):
            continue
        if _FRAME.match(line):
            n += 1
            continue
        name, *vals = line.split()
        if name != "root" and name not in skeleton.bones:
            raise ValueError(f"{p}:{lineno}: bone {name!r} is not in the skeleton")
        expected = len(skeleton.root_order) if name == "root" else len(skeleton.bones[name].dof)
        if len(vals) != expected:
            raise ValueError(f"{p}:{lineno}: bone {name!r} has {len(vals)} values per frame, its ASF {expected}")
        try:
            rows.setdefault(name, []).append([float(v) for v in vals])
        except ValueError as exc:
            raise ValueError(f"{p}:{lineno}: not a number in {line[:60]!r}") from exc
    if n == 0:
        raise ValueError(f"{p}: no frames (not an AMC file)")
    out = {}
    for name, lines in rows.items():
        if len(lines) != n:
            raise ValueError(f"{p}: bone {name!r} has {len(lines)} values lines for {n} frames")
        out[name] = np.asarray(lines, dtype=float).reshape(n, -1)
    if "root" not in out:
        raise ValueError(f"{p}: no root lines")
    return out


def _euler_xyz(deg: np.ndarray) -> np.ndarray:
    """``(..., 3)`` XYZ Euler angles (degrees) → ``(..., 3, 3)`` ``Rz·Ry·Rx`` (rotations about fixed axes)."""
    flat = np.asarray(deg, dtype=float).reshape(-1, 3)
    return Rotation.from_euler("xyz", flat, degrees=True).as_matrix().reshape(deg.shape[:-1] + (3, 3))


def joint_positions(skeleton: AsfSkeleton, motion: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Forward kinematics (module docstring): bone (and ``root``) → ``(T, 3)`` position of its end, metres,
    in the skeleton's frame (CMU: +Y up)."""
    root = motion["root"]
    T = len(root)
    ch = {c: root[:, i] for i, c in enumerate(skeleton.root_order)}
    zeros = np.zeros(T)
    trans = np.stack([ch.get("tx", zeros), ch.get("ty", zeros), ch.get("tz", zeros)], axis=1)
    rot = np.stack([ch.get("rx", zeros), ch.get("ry", zeros), ch.get("rz", zeros)], axis=1)
    c = _euler_xyz(skeleton.root_orientation_deg)
    frames = {"root": c @ _euler_xyz(rot) @ c.T}
    ends = {"root": trans * skeleton.metres_per_unit}
    for name in skeleton.order:
        bone = skeleton.bones[name]
        angles = np.zeros((T, 3))
        vals = motion.get(name)
        if vals is not None:
            for i, axis in enumerate(bone.dof):
                angles[:, _AXES.index(axis)] = vals[:, i]
        c = _euler_xyz(bone.axis_deg)
        local = frames[skeleton.parent[name]] @ (c @ _euler_xyz(angles) @ c.T)
        frames[name] = local
        offset = local @ (bone.direction * bone.length * skeleton.metres_per_unit)
        ends[name] = ends[skeleton.parent[name]] + offset
    return ends


def read_asf_amc(asf: PathLike, amc: PathLike) -> tuple[np.ndarray, list[str]]:
    """``(T, N, 3)`` metres of every bone's end (and the root) and their names, for one motion of one skeleton."""
    skel = read_asf(asf)
    ends = joint_positions(skel, read_amc(amc, skel))
    names = list(ends)
    return np.stack([ends[n] for n in names], axis=1), names
