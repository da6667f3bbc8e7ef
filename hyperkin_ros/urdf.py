"""Safe URDF loading: untrusted XML in, a validated yourdfpy robot out (numpy + lxml only).

A ``robot_description`` can be published by any node on the network, so the
XML is treated as hostile: documents that declare entities or a DTD are
refused, external entities and the network are never touched, sizes are
capped, and every structural problem raises :class:`ValueError` naming the
offending element.  yourdfpy parses the element contents (origins, axes,
limits, mimic, geometry).
"""

from __future__ import annotations

import heapq
import os
import re
from dataclasses import dataclass

import numpy as np
from lxml import etree
from yourdfpy import URDF
from yourdfpy.urdf import Robot

__all__ = ["MAX_URDF_BYTES", "MAX_ELEMENTS", "MAX_GEOMETRY_SIZE", "ParsedURDF", "load_urdf"]

MAX_URDF_BYTES = 16 * 1024 * 1024
"""Largest URDF accepted (bytes). Real robot descriptions are well below 1 MiB."""

MAX_ELEMENTS = 1024
"""Most links, and most joints, accepted in one URDF.

Humanoids with hands have a few hundred links; at 1024 a chain still loads in
about 0.1 s and evaluates in under 1 ms, while 4096 took tens of seconds."""

SUPPORTED_JOINTS = ("revolute", "continuous", "prismatic", "fixed")

MAX_GEOMETRY_SIZE = 1e6
"""Largest accepted box size, cylinder/sphere dimension and |mesh scale| (larger ones overflow
the bounds)."""

_DOCTYPE = re.compile(rb"<!DOCTYPE|<!ENTITY", re.IGNORECASE)


@dataclass(frozen=True)
class ParsedURDF:
    """A validated URDF: the yourdfpy robot, its root link and links in topological order."""

    robot: Robot
    root: str
    link_order: tuple[str, ...]  # root first, every parent before its children
    source: str  # file path, or "<string>"


def _read(source) -> tuple[bytes, str]:
    if isinstance(source, (bytes, bytearray)):
        return bytes(source), "<string>"
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"URDF must be a path or an XML string, got {type(source).__name__}")
    text = os.fspath(source)
    if text.lstrip().startswith("<"):
        return text.encode("utf-8"), "<string>"
    if os.path.isdir(text):
        raise ValueError(f"URDF path {text!r} is a directory, not a URDF file")
    if not os.path.isfile(text):
        raise ValueError(f"URDF file not found: {text!r} (nor is it an XML string)")
    size = os.path.getsize(text)
    if size > MAX_URDF_BYTES:
        raise ValueError(f"URDF {text!r} is {size} bytes, more than the {MAX_URDF_BYTES} accepted")
    with open(text, "rb") as fh:
        return fh.read(), text


def _parse_xml(data: bytes, where: str) -> etree._Element:
    if len(data) > MAX_URDF_BYTES:
        raise ValueError(
            f"URDF {where} is {len(data)} bytes, more than the {MAX_URDF_BYTES} accepted"
        )
    if _DOCTYPE.search(data):
        raise ValueError(
            f"URDF {where} declares a DOCTYPE or XML entities; entity expansion is refused "
            "(external entities and entity bombs are never resolved)"
        )
    parser = etree.XMLParser(
        resolve_entities=False,
        no_network=True,
        load_dtd=False,
        dtd_validation=False,
        huge_tree=False,
        remove_blank_text=True,
        remove_comments=True,
    )
    try:
        root = etree.fromstring(data, parser=parser)
    except etree.XMLSyntaxError as exc:
        raise ValueError(f"URDF {where} is not well-formed XML: {exc}") from None
    if root is None or not isinstance(root.tag, str) or etree.QName(root).localname != "robot":
        tag = None if root is None else root.tag
        raise ValueError(f"URDF {where}: root element must be <robot>, got <{tag}>")
    return root


def _require(elem, attr: str, what: str) -> str:
    value = elem.get(attr)
    if value is None or value == "":
        raise ValueError(f"URDF {what} has no '{attr}' attribute")
    return value


def _floats(text: str | None, count: int, what: str) -> None:
    if text is None:
        return
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise ValueError(f"URDF {what}: {text!r} is not a list of numbers") from None
    if len(values) != count:
        raise ValueError(f"URDF {what}: expected {count} numbers, got {len(values)} in {text!r}")
    if not all(np.isfinite(values)):
        raise ValueError(f"URDF {what}: non-finite value in {text!r}")


def _check_link_numbers(link, name: str) -> None:
    """Origins of <visual>/<collision>/<inertial> finite; geometry sizes and mesh scales not
    enormous."""
    for tag in ("visual", "collision", "inertial"):
        for k, elem in enumerate(link.findall(tag)):
            what = f"link {name!r} <{tag}>[{k}]"
            origin = elem.find("origin")
            if origin is not None:
                _floats(origin.get("xyz"), 3, f"{what} origin xyz")
                _floats(origin.get("rpy"), 3, f"{what} origin rpy")
            geom = elem.find("geometry")
            for shape, attr in (
                ("box", "size"),
                ("cylinder", "radius"),
                ("cylinder", "length"),
                ("sphere", "radius"),
                ("mesh", "scale"),
            ):
                for g in () if geom is None else geom.findall(shape):
                    # signs, zeros and counts are checked with the geometry (bounds); here only
                    # magnitudes that would overflow every bound
                    try:
                        v = np.abs(np.array([float(x) for x in (g.get(attr) or "").split()]))
                    except ValueError:
                        continue
                    if np.any(v > MAX_GEOMETRY_SIZE):
                        raise ValueError(
                            f"URDF {what}: {shape} {attr} {g.get(attr)!r} is larger than "
                            f"{MAX_GEOMETRY_SIZE:g} in magnitude"
                        )


def _check_structure(root: etree._Element, where: str) -> None:
    links = root.findall("link")
    joints = root.findall("joint")
    for kind, elems in (("links", links), ("joints", joints)):
        if len(elems) > MAX_ELEMENTS:
            raise ValueError(
                f"URDF {where} has {len(elems)} {kind}; at most {MAX_ELEMENTS} are accepted"
            )
    if not links:
        raise ValueError(f"URDF {where} has no <link> elements")
    seen: set[str] = set()
    for link in links:
        name = _require(link, "name", "<link>")
        if name in seen:
            raise ValueError(f"URDF {where}: duplicate link name {name!r}")
        seen.add(name)
        _check_link_numbers(link, name)
    jseen: set[str] = set()
    for joint in joints:
        name = _require(joint, "name", "<joint>")
        what = f"joint {name!r}"
        if name in jseen:
            raise ValueError(f"URDF {where}: duplicate joint name {name!r}")
        jseen.add(name)
        jtype = _require(joint, "type", what)
        if jtype not in SUPPORTED_JOINTS:
            raise ValueError(
                f"URDF {what} has type {jtype!r}; supported: {', '.join(SUPPORTED_JOINTS)}"
            )
        for tag in ("parent", "child"):
            elem = joint.find(tag)
            if elem is None:
                raise ValueError(f"URDF {what} has no <{tag}> element")
            link = _require(elem, "link", f"{what} <{tag}>")
            if link not in seen:
                raise ValueError(f"URDF {what} refers to missing {tag} link {link!r}")
        origin = joint.find("origin")
        if origin is not None:
            _floats(origin.get("xyz"), 3, f"{what} origin xyz")
            _floats(origin.get("rpy"), 3, f"{what} origin rpy")
        axis = joint.find("axis")
        if axis is not None and jtype != "fixed":
            _floats(axis.get("xyz"), 3, f"{what} axis")
            xyz = np.array([float(v) for v in axis.get("xyz", "1 0 0").split()])
            if np.linalg.norm(xyz) < 1e-12:
                raise ValueError(f"URDF {what} has a zero axis")
        mimic = joint.find("mimic")
        if mimic is not None:
            _require(mimic, "joint", f"{what} <mimic>")
            for attr in ("multiplier", "offset"):
                _floats(mimic.get(attr), 1, f"{what} mimic {attr}")


def _topology(robot: Robot, where: str) -> tuple[str, tuple[str, ...]]:
    parent_joint: dict[str, str] = {}
    children: dict[str, list[str]] = {link.name: [] for link in robot.links}
    for joint in robot.joints:
        if joint.child in parent_joint:
            raise ValueError(
                f"URDF {where}: link {joint.child!r} is the child of both joints "
                f"{parent_joint[joint.child]!r} and {joint.name!r}"
            )
        parent_joint[joint.child] = joint.name
        children[joint.parent].append(joint.child)
    roots = [link.name for link in robot.links if link.name not in parent_joint]
    if len(roots) != 1:
        if not roots:
            raise ValueError(
                f"URDF {where}: no root link (every link has a parent: the joints form a cycle)"
            )
        raise ValueError(f"URDF {where}: {len(roots)} root links {roots[:5]}; a URDF is one tree")
    # Stable topological order (Kahn): URDF document order, each link after its parent.
    doc = {link.name: i for i, link in enumerate(robot.links)}
    placed: list[str] = []
    heap = [(doc[roots[0]], roots[0])]
    while heap:
        _, name = heapq.heappop(heap)
        placed.append(name)
        for child in children[name]:
            heapq.heappush(heap, (doc[child], child))
    if len(placed) != len(robot.links):
        cyc = sorted(set(children) - set(placed))
        raise ValueError(
            f"URDF {where}: links {cyc[:5]} are not reachable from root "
            f"{roots[0]!r} (their joints form a cycle)"
        )
    return roots[0], tuple(placed)


def load_urdf(source) -> ParsedURDF:
    """Parse and validate a URDF given as a file path or an XML string (or bytes).

    Raises ``ValueError`` naming the problem: not XML, entities, sizes, missing
    or duplicate names, missing parent/child links, unsupported joint types,
    cycles, non-finite numbers, zero axes, bad mimic references.
    """
    data, where = _read(source)
    root = _parse_xml(data, where)
    _check_structure(root, where)
    try:
        robot = URDF._parse_robot(xml_element=root)
    except Exception as exc:  # yourdfpy raises bare KeyError/AttributeError on odd input
        raise ValueError(
            f"URDF {where} could not be parsed: {type(exc).__name__}: {exc}"
        ) from None
    root_link, order = _topology(robot, where)
    joints = {j.name: j for j in robot.joints}
    for joint in robot.joints:
        if joint.mimic is not None:
            target = joints.get(joint.mimic.joint)
            if target is None:
                raise ValueError(
                    f"URDF joint {joint.name!r} mimics unknown joint {joint.mimic.joint!r}"
                )
            if target.type == "fixed":
                raise ValueError(f"URDF joint {joint.name!r} mimics fixed joint {target.name!r}")
            if joint.type == "fixed":
                raise ValueError(f"URDF joint {joint.name!r} is fixed but has a <mimic>")
    return ParsedURDF(robot=robot, root=root_link, link_order=order, source=where)
