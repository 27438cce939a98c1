# SPDX-License-Identifier: BSD-3-Clause
"""Write, recover and index rosbag2-compatible MCAP bags without ROS.

A bag is a directory holding ``metadata.yaml`` (rosbag2 metadata, version 9 as written by
Jazzy) and one MCAP file ``<name>_0.mcap`` with profile ``ros2``: one schema per message type
(encoding ``ros2msg``, the full definition text as rosbag2's ``LocalMessageDefinitionSource``
builds it), one channel per topic (message encoding ``cdr``, metadata ``offered_qos_profiles``
and ``topic_type_hash``), and the serialized CDR messages, unchanged, in compressed chunks.

The MCAP file is written without user-space buffering, chunk by chunk, so a process killed with
SIGKILL leaves every finished chunk on disk; :func:`recover_bag` turns such a file back into a
complete bag. This package imports no ROS package: message definitions are read from the
``.msg`` files of the ament prefixes.

Modules, one concern each:

``definitions``
    Full message definitions and REP-2011 type hashes, from the installed interface files.
``metadata``
    ``metadata.yaml`` (rosbag2 version 9) and the offered-QoS YAML of a channel.
``writer``
    :class:`BagWriter`, the MCAP writer.
``recover``
    Reading damaged files, :func:`recover_bag`, :func:`rebuild_metadata` and the
    ``impact_qp bag-recover`` command (:func:`main`; also ``python -m impact_qp.bag``).
"""

# Every public name of the former single module impact_qp/bag.py stays importable from here.
from impact_qp.bag.definitions import (  # noqa: F401
    message_definition, message_definition_with_encoding, type_description_hash,
    type_description_hash_of)
from impact_qp.bag.errors import BagError
from impact_qp.bag.metadata import (  # noqa: F401
    format_qos_profiles, INFINITE_DURATION, METADATA_FILENAME, METADATA_VERSION, ROS_DISTRO)
from impact_qp.bag.recover import (  # noqa: F401
    DAMAGED_SUFFIX, main, rebuild_metadata, recover_bag, RecoveryResult)
from impact_qp.bag.writer import BagWriter, LIBRARY  # noqa: F401

__all__ = [
    'BagError',
    'BagWriter',
    'INFINITE_DURATION',
    'format_qos_profiles',
    'main',
    'message_definition',
    'message_definition_with_encoding',
    'rebuild_metadata',
    'recover_bag',
    'RecoveryResult',
    'type_description_hash',
]
