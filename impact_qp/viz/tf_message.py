# SPDX-License-Identifier: BSD-3-Clause
"""``tf2_msgs/msg/TFMessage`` without tf2_msgs installed (it has no PyPI wheel).

The type is one field, ``geometry_msgs/TransformStamped[] transforms``: the text of
tf2_msgs' ``TFMessage.msg`` in ROS 2 (Jazzy) is that line. What a bag needs of it is built
from it and the installed geometry_msgs files:

- :func:`tf_message_definition`: the full ``ros2msg`` schema text, concatenated the way
  rosbag2 does (:mod:`impact_qp.bag.definitions`);
- :func:`tf_message_type_hash`: its REP-2011 type hash (``RIHS01_``), computed from the
  installed type descriptions of the nested types as rosidl does (:func:`rihs01`, checked in
  the tests against the hashes rosidl installed for other types);
- :func:`tf_message_encoder`: CDR bytes from a dict, by mcap's ros2 serializer
  (``mcap_ros2``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from typing import Any, Callable, Dict, List

from impact_qp.bag.definitions import _prefix_dirs, _Resolver
from impact_qp.bag.errors import BagError

TF_MESSAGE_TYPE = 'tf2_msgs/msg/TFMessage'
TF_MESSAGE_MSG = 'geometry_msgs/TransformStamped[] transforms\n'
TRANSFORM_STAMPED_TYPE = 'geometry_msgs/msg/TransformStamped'
# type_description_interfaces/msg/FieldType: FIELD_TYPE_NESTED_TYPE_UNBOUNDED_SEQUENCE
_NESTED_UNBOUNDED_SEQUENCE = 145


@functools.lru_cache(maxsize=None)
def tf_message_definition() -> str:
    """The full ``ros2msg`` definition of TFMessage, as rosbag2 writes it in a schema."""
    resolver = _Resolver(_prefix_dirs())
    resolver._texts[(TF_MESSAGE_TYPE, 'msg')] = TF_MESSAGE_MSG
    return resolver.full_text(TF_MESSAGE_TYPE, 'msg')


def installed_type_description(type_name: str) -> Dict[str, Any]:
    """``type_description_msg`` of the ``.json`` rosidl installs beside ``pkg/msg/Type.msg``.

    Raises:
        BagError: no such file in the ament prefixes.

    """
    package, _, name = type_name.split('/')
    relative = os.path.join('share', package, 'msg', name + '.json')
    for prefix in _prefix_dirs():
        path = os.path.join(prefix, relative)
        if os.path.isfile(path):
            with open(path, 'rb') as stream:
                return json.load(stream)['type_description_msg']
    raise BagError(f'no {relative} in {_prefix_dirs()}')


def rihs01(type_description_msg: Dict[str, Any]) -> str:
    """REP-2011 hash of a type description (``type_description`` and its
    ``referenced_type_descriptions``): SHA-256 of its JSON without the default values, keys
    in their order, separators ``', '`` and ``': '``."""
    def strip(td: Dict[str, Any]) -> Dict[str, Any]:
        return {'type_name': td['type_name'],
                'fields': [{'name': f['name'], 'type': {
                    'type_id': f['type']['type_id'], 'capacity': f['type']['capacity'],
                    'string_capacity': f['type']['string_capacity'],
                    'nested_type_name': f['type']['nested_type_name']}}
                    for f in td['fields']]}

    referenced = sorted(type_description_msg['referenced_type_descriptions'],
                        key=lambda td: td['type_name'])
    hashable = {'type_description': strip(type_description_msg['type_description']),
                'referenced_type_descriptions': [strip(td) for td in referenced]}
    text = json.dumps(hashable, ensure_ascii=True, allow_nan=False, indent=None,
                      separators=(', ', ': '), sort_keys=False)
    return 'RIHS01_' + hashlib.sha256(text.encode('utf-8')).hexdigest()


def tf_message_type_description() -> Dict[str, Any]:
    """The type description of TFMessage, built on TransformStamped's installed one."""
    nested = installed_type_description(TRANSFORM_STAMPED_TYPE)
    referenced: List[Dict[str, Any]] = [nested['type_description']]
    names = {TRANSFORM_STAMPED_TYPE}
    for td in nested['referenced_type_descriptions']:
        if td['type_name'] not in names:
            names.add(td['type_name'])
            referenced.append(td)
    field = {'name': 'transforms',
             'type': {'type_id': _NESTED_UNBOUNDED_SEQUENCE, 'capacity': 0,
                      'string_capacity': 0, 'nested_type_name': TRANSFORM_STAMPED_TYPE},
             'default_value': ''}
    return {'type_description': {'type_name': TF_MESSAGE_TYPE, 'fields': [field]},
            'referenced_type_descriptions': sorted(referenced, key=lambda td: td['type_name'])}


@functools.lru_cache(maxsize=None)
def tf_message_type_hash() -> str:
    """``RIHS01_...`` of tf2_msgs/msg/TFMessage."""
    return rihs01(tf_message_type_description())


def tf_message_encoder() -> Callable[[Any], bytes]:
    """A function: TFMessage as a dict (``{'transforms': [{'header': {'stamp': {'sec',
    'nanosec'}, 'frame_id'}, 'child_frame_id', 'transform': {'translation': {x, y, z},
    'rotation': {x, y, z, w}}}, ...]}``) -> CDR bytes with their encapsulation header."""
    from mcap_ros2._dynamic import serialize_dynamic
    return serialize_dynamic(TF_MESSAGE_TYPE, tf_message_definition())[TF_MESSAGE_TYPE]
