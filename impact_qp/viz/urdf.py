# SPDX-License-Identifier: BSD-3-Clause
"""URDF helpers for viewers: mesh URIs and the tree of links, joints and visuals.

pybullet needs absolute mesh paths (:func:`impact_qp.core.robots.prepared_urdf_text` makes
them); RViz2 and Foxglove resolve URIs. :func:`viewer_urdf` turns every mesh of the
example-robot-data install back into ``package://example-robot-data/...`` (how that
package's own URDFs write them) and any other absolute path into ``file://...``;
:func:`local_urdf` goes the other way for a renderer on this machine. No ROS, no pybullet.
"""

from __future__ import annotations

import dataclasses
import os
import re
import xml.etree.ElementTree as ET
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin

from impact_qp.core.errors import ConfigurationError

EXAMPLE_ROBOT_DATA = 'example-robot-data'
_MESH_FILENAME_RE = re.compile(r'(<mesh\b[^>]*?\bfilename\s*=\s*)(["\'])([^"\']+)(["\'])')
_URI_SCHEMES = ('package://', 'file://', 'http://', 'https://', 'model://')

Vec3 = Tuple[float, float, float]


def _erd_root() -> Optional[str]:
    """The example-robot-data share folder (real path), or None when it is not installed."""
    try:
        from impact_qp.core.robots import example_robot_data_root
        return os.path.realpath(str(example_robot_data_root()))
    except Exception:   # noqa: B902 - not installed: every mesh becomes a file:// URI
        return None


def viewer_uri(filename: str, erd_root: Optional[str] = None) -> str:
    """The URI a viewer resolves for a mesh ``filename`` (an absolute path or a URI).

    A file of the example-robot-data install becomes ``package://example-robot-data/<path
    inside the package>``; any other absolute path ``file://<path>``; a URI is kept.
    """
    if filename.startswith(_URI_SCHEMES):
        return filename
    if not os.path.isabs(filename):
        return filename
    real = os.path.realpath(filename)
    if erd_root:
        root = erd_root.rstrip(os.sep) + os.sep
        if real.startswith(root):
            return f'package://{EXAMPLE_ROBOT_DATA}/{real[len(root):]}'
    return 'file://' + real


def local_path(uri: str, erd_root: Optional[str] = None) -> str:
    """The local file of a mesh URI (inverse of :func:`viewer_uri`).

    ``package://example-robot-data/...`` is looked up in the installed example-robot-data,
    other packages in ``share/<pkg>`` of the ``AMENT_PREFIX_PATH`` prefixes.

    Raises:
        ConfigurationError: the file is not on this machine.

    """
    if uri.startswith('file://'):
        path = uri[len('file://'):]
    elif uri.startswith('package://'):
        package, _, rest = uri[len('package://'):].partition('/')
        candidates = []
        if package == EXAMPLE_ROBOT_DATA:
            root = erd_root or _erd_root()
            if root:
                candidates.append(os.path.join(root, rest))
        for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
            if prefix:
                candidates.append(os.path.join(prefix, 'share', package, rest))
        path = next((c for c in candidates if os.path.isfile(c)), '')
        if not path:
            raise ConfigurationError(f'mesh {uri}: package {package!r} not found on this '
                                     'machine (example-robot-data or AMENT_PREFIX_PATH)')
    else:
        path = uri
    if not os.path.isfile(path):
        raise ConfigurationError(f'mesh {uri}: no such file {path}')
    return path


def _replace_mesh_filenames(text: str, convert) -> str:
    return _MESH_FILENAME_RE.sub(
        lambda m: f'{m.group(1)}{m.group(2)}{convert(m.group(3))}{m.group(4)}', text)


def viewer_urdf(text: str) -> str:
    """URDF text whose mesh filenames are URIs a viewer resolves (:func:`viewer_uri`)."""
    root = _erd_root()
    return _replace_mesh_filenames(text, lambda name: viewer_uri(name, root))


def local_urdf(text: str) -> str:
    """URDF text whose mesh filenames are local paths (:func:`local_path`), for pybullet."""
    root = _erd_root()
    return _replace_mesh_filenames(text, lambda name: local_path(name, root))


@dataclasses.dataclass(frozen=True)
class Visual:
    """One ``<visual>`` of a link.

    Attributes:
        link: the link's name.
        kind: ``mesh``, ``box``, ``sphere`` or ``cylinder``.
        xyz, rpy: the visual's origin in the link frame [m, rad].
        size: what a marker's ``scale`` is for it: the mesh scale, the box size, the sphere's
            diameter (three times), or (diameter, diameter, length) of a cylinder [m].
        mesh: the mesh filename as written in the URDF (``''`` for a primitive).
        rgba: the material colour, or None when the URDF gives none.

    """

    link: str
    kind: str
    xyz: Vec3
    rpy: Vec3
    size: Vec3
    mesh: str = ''
    rgba: Optional[Tuple[float, float, float, float]] = None


@dataclasses.dataclass(frozen=True)
class Joint:
    """One ``<joint>``: its type, the two links and the origin of the child in the parent."""

    name: str
    type: str
    parent: str
    child: str
    xyz: Vec3
    rpy: Vec3


@dataclasses.dataclass
class UrdfTree:
    """The links, joints and visuals of a URDF, and its root link."""

    name: str
    root: str
    links: List[str]
    joints: List[Joint]
    visuals: List[Visual]

    @property
    def fixed_joints(self) -> List[Joint]:
        return [j for j in self.joints if j.type == 'fixed']

    @property
    def moving_joints(self) -> List[Joint]:
        return [j for j in self.joints if j.type != 'fixed']


def _floats(text: Optional[str], default: Sequence[float], count: int = 3) -> Tuple[float, ...]:
    if text is None or not text.split():
        return tuple(float(v) for v in default)
    values = tuple(float(v) for v in text.split())
    if len(values) != count:
        raise ConfigurationError(f'URDF: expected {count} numbers, got {text!r}')
    return values


def _origin(element: Optional[ET.Element]) -> Tuple[Vec3, Vec3]:
    if element is None:
        return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    return (_floats(element.get('xyz'), (0, 0, 0)), _floats(element.get('rpy'), (0, 0, 0)))


def _material_colors(root: ET.Element) -> Dict[str, Tuple[float, ...]]:
    colors = {}
    for material in root.findall('material'):
        color = material.find('color')
        if material.get('name') and color is not None and color.get('rgba'):
            colors[material.get('name')] = _floats(color.get('rgba'), (1, 1, 1, 1), 4)
    return colors


def _visual(link: str, element: ET.Element, colors) -> Optional[Visual]:
    geometry = element.find('geometry')
    if geometry is None or len(geometry) == 0:
        return None
    shape = geometry[0]
    xyz, rpy = _origin(element.find('origin'))
    rgba = None
    material = element.find('material')
    if material is not None:
        color = material.find('color')
        if color is not None and color.get('rgba'):
            rgba = _floats(color.get('rgba'), (1, 1, 1, 1), 4)
        else:
            rgba = colors.get(material.get('name'))
    if shape.tag == 'mesh':
        return Visual(link, 'mesh', xyz, rpy, _floats(shape.get('scale'), (1, 1, 1)),
                      shape.get('filename', ''), rgba)
    if shape.tag == 'box':
        return Visual(link, 'box', xyz, rpy, _floats(shape.get('size'), (0, 0, 0)), '', rgba)
    if shape.tag == 'sphere':
        d = 2.0 * float(shape.get('radius', 0.0))
        return Visual(link, 'sphere', xyz, rpy, (d, d, d), '', rgba)
    if shape.tag == 'cylinder':
        d = 2.0 * float(shape.get('radius', 0.0))
        return Visual(link, 'cylinder', xyz, rpy, (d, d, float(shape.get('length', 0.0))), '',
                      rgba)
    return None


def parse_urdf(text: str) -> UrdfTree:
    """The tree of a URDF text.

    Raises:
        ConfigurationError: not a URDF, or not a tree with one root.

    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ConfigurationError(f'robot description is not valid XML: {exc}') from exc
    if root.tag != 'robot':
        raise ConfigurationError(f'robot description is not a URDF (root tag {root.tag!r})')
    colors = _material_colors(root)
    links = [el.get('name') for el in root.findall('link')]
    joints, visuals = [], []
    for el in root.findall('joint'):
        xyz, rpy = _origin(el.find('origin'))
        parent, child = el.find('parent'), el.find('child')
        if parent is None or child is None:
            raise ConfigurationError(f'URDF joint {el.get("name")!r} lacks a parent or child')
        joints.append(Joint(el.get('name'), el.get('type', ''), parent.get('link'),
                            child.get('link'), xyz, rpy))
    for el in root.findall('link'):
        for visual in el.findall('visual'):
            v = _visual(el.get('name'), visual, colors)
            if v is not None:
                visuals.append(v)
    children = {j.child for j in joints}
    roots = [name for name in links if name not in children]
    if len(roots) != 1:
        raise ConfigurationError(f'URDF has {len(roots)} root links {roots}, expected one')
    return UrdfTree(root.get('name', ''), roots[0], links, joints, visuals)


def quaternion_xyzw(R: np.ndarray) -> Tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Pinocchio's)."""
    q = pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs()
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w) (Pinocchio's)."""
    x, y, z, w = (float(v) for v in q)
    return pin.Quaternion(w, x, y, z).matrix()


def mesh_files(text: str) -> List[str]:
    """Every mesh filename of a URDF text, as written."""
    return [m.group(3) for m in _MESH_FILENAME_RE.finditer(text)]
