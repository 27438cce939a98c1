# SPDX-License-Identifier: BSD-3-Clause
"""Message definitions and REP-2011 type hashes of message types, from installed files.

The full definition text is built the way rosbag2_cpp's ``LocalMessageDefinitionSource``
builds it, byte for byte, from the ``.msg`` (else ``.idl``) files of the ament prefixes; the
type hash (``RIHS01_...``) is read from the ``.json`` type description rosidl installs beside
them. No ROS package is imported.
"""

import json
import os
import re
import sys
from typing import Dict, List, Sequence, Tuple

from impact_qp.bag.errors import BagError

_DELIMITER = '=' * 80 + '\n'

# foo_msgs/Bar or foo_msgs/msg/Bar (rosbag2 accepts srv/ too; services are not recorded here)
_PACKAGE_TYPENAME_RE = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$')
# Field types of a .msg file. Python's re and ECMAScript std::regex agree on this pattern:
# '^' only matches at the very start of the text, later fields start after a newline.
_MSG_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+', re.ASCII)
# #include "foo_msgs/msg/Bar.idl" in .idl files
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)', re.ASCII)
_PRIMITIVE_TYPES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string'))


def _prefix_dirs() -> List[str]:
    """Return the ament prefixes searched for interface files, in search order."""
    dirs: List[str] = []
    for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if entry and entry not in dirs:
            dirs.append(entry)
    if sys.prefix not in dirs:
        dirs.append(sys.prefix)
    return dirs


class _DefinitionNotFound(BagError):
    """An interface file is missing in every searched prefix."""


class _Resolver:
    """Build full definitions the way rosbag2's LocalMessageDefinitionSource does."""

    def __init__(self, prefixes: Sequence[str]):
        self.prefixes = list(prefixes)
        self._texts: Dict[Tuple[str, str], str] = {}

    def _load(self, type_name: str, fmt: str) -> str:
        key = (type_name, fmt)
        if key in self._texts:
            return self._texts[key]
        match = _PACKAGE_TYPENAME_RE.match(type_name)
        if match is None:
            raise BagError(
                f'message type name {type_name!r} not understood: expected pkg/msg/Type')
        package, name = match.group(1), match.group(2)
        relative = os.path.join('share', package, 'msg', name + '.' + fmt)
        for prefix in self.prefixes:
            path = os.path.join(prefix, relative)
            if os.path.isfile(path):
                with open(path, 'rb') as stream:
                    text = stream.read().decode('utf-8')
                self._texts[key] = text
                return text
        raise _DefinitionNotFound(
            f'no {relative} for message type {type_name!r} in any of '
            f'{self.prefixes} (AMENT_PREFIX_PATH, then sys.prefix)')

    @staticmethod
    def _dependencies(text: str, fmt: str, package: str) -> List[str]:
        deps = set()
        if fmt == 'msg':
            for match in _MSG_FIELD_TYPE_RE.finditer(text):
                field_type = match.group(1)
                if field_type in _PRIMITIVE_TYPES:
                    continue
                deps.add(field_type if '/' in field_type else package + '/' + field_type)
        else:
            deps.update(match.group(1) for match in _IDL_INCLUDE_RE.finditer(text))
        return sorted(deps)  # std::set<std::string> order

    def full_text(self, root_type: str, fmt: str) -> str:
        seen = set()
        tag = 'MSG' if fmt == 'msg' else 'IDL'

        def append(type_name: str, depth: int) -> str:
            if depth <= 0:
                raise BagError(f'maximum recursion depth resolving definition of {root_type}')
            text = self._load(type_name, fmt)
            match = _PACKAGE_TYPENAME_RE.match(type_name)
            result = text
            for dep in self._dependencies(text, fmt, match.group(1)):
                if dep not in seen:
                    seen.add(dep)
                    result += '\n' + _DELIMITER + f'{tag}: {dep}\n' + append(dep, depth - 1)
            return result

        if fmt == 'msg':
            return append(root_type, 50)
        return _DELIMITER + f'IDL: {root_type}\n' + append(root_type, 50)


def message_definition_with_encoding(type_name: str) -> Tuple[str, str]:
    """
    Return ``(encoding, text)`` of the full definition of ``type_name``, as rosbag2 does.

    The ``.msg`` form (encoding ``ros2msg``) is tried first; when a ``.msg`` file of the type or
    of a nested type is missing, rosbag2 falls back to the ``.idl`` files (``ros2idl``).

    :raises BagError: when neither form can be found.
    """
    resolver = _Resolver(_prefix_dirs())
    try:
        return 'ros2msg', resolver.full_text(type_name, 'msg')
    except _DefinitionNotFound as msg_error:
        try:
            return 'ros2idl', resolver.full_text(type_name, 'idl')
        except _DefinitionNotFound:
            raise BagError(str(msg_error)) from None


def type_description_hash(type_name: str) -> str:
    """
    Return the REP-2011 type hash (``RIHS01_...``) of ``pkg/msg/Type``, or ``''``.

    It is read from the ``share/<pkg>/msg/<Type>.json`` type description that rosidl installs
    next to the ``.msg`` file; an empty string means no such file was found.
    """
    match = _PACKAGE_TYPENAME_RE.match(type_name)
    if match is None:
        return ''
    full_name = f'{match.group(1)}/msg/{match.group(2)}'
    relative = os.path.join('share', match.group(1), 'msg', match.group(2) + '.json')
    for prefix in _prefix_dirs():
        path = os.path.join(prefix, relative)
        if not os.path.isfile(path):
            continue
        try:
            with open(path, 'rb') as stream:
                hashes = json.load(stream).get('type_hashes', [])
        except (OSError, ValueError, AttributeError):
            return ''
        for entry in hashes:
            if isinstance(entry, dict) and entry.get('type_name') == full_name:
                return str(entry.get('hash_string', ''))
        return ''
    return ''


def message_definition(type_name: str) -> str:
    """
    Return the full ``ros2msg`` definition of a message type, byte for byte as rosbag2 writes.

    The text is the type's own ``.msg`` file, unchanged (comments and blank lines kept),
    followed by each nested type once, depth first, the nested types of one file in sorted
    order; each nested definition comes after a newline, a line of 80 ``=`` and a line
    ``MSG: <name>`` where ``<name>`` is spelled as in the field declaration (usually
    ``pkg/Type``, e.g. ``MSG: std_msgs/Header``), as rosbag2_cpp does.

    :param type_name: ``pkg/msg/Type`` or ``pkg/Type``.
    :raises BagError: when a ``.msg`` file is missing; the message names the type and the
        searched prefixes.
    """
    return _Resolver(_prefix_dirs()).full_text(type_name, 'msg')


type_description_hash_of = type_description_hash  # name not shadowed by parameters
