# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp bag-tf BAG``: ``/tf`` and ``/tf_static`` in a recorded bag, so that a viewer
(Foxglove's 3D panel, RViz2 through ``ros2 bag play``) shows the arm moving.

The transforms come from the bag alone: the URDF of its ``/robot_description`` (the one the
bridge simulated, tip included) and Pinocchio's forward kinematics of every ``/joint_states``
message (copies of one stamp, the bridge's republished start state, give one ``/tf``).

- ``/tf`` (reliable, volatile): one TFMessage per joint state, with the transform parent link
  -> child link of every moving joint, ``header.stamp`` = the joint state's stamp, written
  with its log time.
- ``/tf_static`` (reliable, transient local): one TFMessage with every fixed joint, plus
  ``world`` -> the root link when the URDF's root has another name (the markers' frame),
  written with the bag's first log time.

Both are ``tf2_msgs/msg/TFMessage`` (:mod:`impact_qp.viz.tf_message`: the real definition
and type hash, CDR by mcap's ros2 serializer). The bag is rewritten: every message kept as
it was (a ``/tf`` or ``/tf_static`` already there is replaced), into a new MCAP file that
then takes the old one's place, and ``metadata.yaml`` is written anew.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from impact_qp.bag import BagError, BagWriter, format_qos_profiles
from impact_qp.core.errors import ImpactQPError
from impact_qp.viz.tf_message import (TF_MESSAGE_TYPE, tf_message_definition,
                                      tf_message_encoder, tf_message_type_hash)
from impact_qp.viz.urdf import parse_urdf, quaternion_xyzw, UrdfTree

TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'
ROBOT_DESCRIPTION_TOPIC = '/robot_description'
JOINT_STATES_TOPIC = '/joint_states'
WORLD_FRAME = 'world'
_TMP_SUFFIX = '.bag_tf_tmp'


def _qos(durability: str, depth: int) -> str:
    return format_qos_profiles([{
        'history': 'keep_last', 'depth': depth, 'reliability': 'reliable',
        'durability': durability, 'deadline': None, 'lifespan': None,
        'liveliness': 'automatic', 'liveliness_lease_duration': None,
        'avoid_ros_namespace_conventions': False}])


@dataclasses.dataclass
class TfResult:
    """What :func:`add_tf` wrote: message counts and the frames."""

    tf_messages: int
    static_transforms: int
    frames: List[str]
    seconds: float


class Kinematics:
    """Pinocchio's forward kinematics of a URDF, as TF transforms parent -> child link."""

    def __init__(self, urdf_text: str) -> None:
        import pinocchio as pin
        self.pin = pin
        self.tree: UrdfTree = parse_urdf(urdf_text)
        self.model = pin.buildModelFromXML(urdf_text)
        self.data = self.model.createData()
        self.q = pin.neutral(self.model)
        self._frame = {name: self.model.getFrameId(name, pin.BODY)
                       for name in self.tree.links}
        self._joint_q: Dict[str, Tuple[int, int]] = {}
        for jid in range(1, self.model.njoints):
            joint = self.model.joints[jid]
            self._joint_q[self.model.names[jid]] = (joint.idx_q, joint.nq)

    def set_positions(self, names: Sequence[str], positions: Sequence[float]) -> None:
        """Joint positions by name (unknown names ignored; a continuous joint's angle is
        stored as cos, sin)."""
        for name, value in zip(names, positions):
            slot = self._joint_q.get(name)
            if slot is None:
                continue
            idx, nq = slot
            if nq == 1:
                self.q[idx] = value
            elif nq == 2:
                self.q[idx], self.q[idx + 1] = np.cos(value), np.sin(value)

    def placements(self) -> Dict[str, Any]:
        """World placement (pinocchio SE3) of every link frame at the current positions."""
        pin = self.pin
        pin.forwardKinematics(self.model, self.data, self.q)
        pin.updateFramePlacements(self.model, self.data)
        return {name: self.data.oMf[fid] for name, fid in self._frame.items()}

    def transforms(self, joints) -> List[Tuple[str, str, np.ndarray, Tuple[float, ...]]]:
        """(parent, child, translation, quaternion x y z w) of each URDF joint given."""
        placement = self.placements()
        out = []
        for joint in joints:
            relative = placement[joint.parent].actInv(placement[joint.child])
            out.append((joint.parent, joint.child, np.array(relative.translation),
                        quaternion_xyzw(relative.rotation)))
        return out


def _transform_dict(stamp: Dict[str, int], parent: str, child: str, translation,
                    quat) -> Dict[str, Any]:
    x, y, z = (float(v) for v in translation)
    qx, qy, qz, qw = (float(v) for v in quat)
    return {'header': {'stamp': stamp, 'frame_id': parent}, 'child_frame_id': child,
            'transform': {'translation': {'x': x, 'y': y, 'z': z},
                          'rotation': {'x': qx, 'y': qy, 'z': qz, 'w': qw}}}


def _mcap_file(bag_dir: str) -> str:
    files = sorted(f for f in os.listdir(bag_dir) if f.endswith('.mcap'))
    if len(files) != 1:
        raise BagError(f'{bag_dir}: expected one .mcap file, found {files or "none"}')
    stem = files[0][:-len('.mcap')]
    if not stem.endswith('_0'):
        raise BagError(f'{bag_dir}: {files[0]} is not named <name>_0.mcap')
    return os.path.join(bag_dir, files[0])


def _stamp(ns: int) -> Dict[str, int]:
    return {'sec': ns // 1_000_000_000, 'nanosec': ns % 1_000_000_000}


def _header_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _read_inputs(path: str) -> Tuple[Optional[str], Optional[int]]:
    """The robot description and the stamp of the first joint state of an MCAP file."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    description, first = None, None
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for topic in (ROBOT_DESCRIPTION_TOPIC, JOINT_STATES_TOPIC):
            for _schema, _channel, _message, decoded in reader.iter_decoded_messages(
                    topics=[topic]):
                if topic == ROBOT_DESCRIPTION_TOPIC:
                    description = decoded.data
                else:
                    first = _header_ns(decoded)
                break
    return description, first


def static_message(kin: Kinematics, stamp_ns: int) -> Dict[str, Any]:
    """The /tf_static TFMessage: every fixed joint, and world -> root when the root link has
    another name."""
    stamp = _stamp(stamp_ns)
    transforms = [_transform_dict(stamp, *t) for t in kin.transforms(kin.tree.fixed_joints)]
    if kin.tree.root != WORLD_FRAME:
        transforms.insert(0, _transform_dict(stamp, WORLD_FRAME, kin.tree.root, (0, 0, 0),
                                             (0, 0, 0, 1)))
    return {'transforms': transforms}


def tf_message(kin: Kinematics, stamp_ns: int, names: Sequence[str],
               positions: Sequence[float]) -> Dict[str, Any]:
    """The /tf TFMessage of one joint state: every moving joint, parent -> child link."""
    kin.set_positions(names, positions)
    stamp = _stamp(stamp_ns)
    return {'transforms': [_transform_dict(stamp, *t)
                           for t in kin.transforms(kin.tree.moving_joints)]}


def add_tf(bag_dir: str, *, compression: str = 'zstd') -> TfResult:
    """Write /tf and /tf_static into the bag at ``bag_dir`` (see the module's docstring).

    One pass over the messages, in log-time order (memory does not grow with the bag): each
    joint state newer than the last one drawn is followed by its /tf (tf2 refuses a repeated
    stamp: the bridge's republished start state gives one).

    Raises:
        BagError: no single ``<name>_0.mcap``, no ``/robot_description`` or no joint state.

    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    start = time.monotonic()
    bag_dir = os.path.abspath(bag_dir)
    path = _mcap_file(bag_dir)
    description, first_ns = _read_inputs(path)
    if not description:
        raise BagError(f'{bag_dir}: no {ROBOT_DESCRIPTION_TOPIC} message (recorded by '
                       'impact_qp experiment from the bridge)')
    if first_ns is None:
        raise BagError(f'{bag_dir}: no {JOINT_STATES_TOPIC} message')
    kin = Kinematics(description)
    static = static_message(kin, first_ns)
    encode = tf_message_encoder()
    tmp_dir = bag_dir.rstrip(os.sep) + _TMP_SUFFIX
    if os.path.exists(tmp_dir):
        shutil.rmtree(tmp_dir)
    stem = os.path.basename(path)[:-len('_0.mcap')]
    definition = ('ros2msg', tf_message_definition())
    type_hash = tf_message_type_hash()
    frames = {t['child_frame_id'] for t in static['transforms']} | \
        {t['header']['frame_id'] for t in static['transforms']}
    count = 0
    try:
        writer = BagWriter(tmp_dir, stem, compression=compression)
        with open(path, 'rb') as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            for channel in summary.channels.values():
                if channel.topic in (TF_TOPIC, TF_STATIC_TOPIC):
                    continue
                schema = summary.schemas[channel.schema_id]
                writer.add_topic(channel.topic, schema.name,
                                 channel.metadata.get('offered_qos_profiles', ''),
                                 type_description_hash=channel.metadata.get(
                                     'topic_type_hash', ''),
                                 definition=(schema.encoding, schema.data.decode('utf-8')))
            writer.add_topic(TF_STATIC_TOPIC, TF_MESSAGE_TYPE, _qos('transient_local', 1),
                             type_description_hash=type_hash, definition=definition)
            writer.add_topic(TF_TOPIC, TF_MESSAGE_TYPE, _qos('volatile', 100),
                             type_description_hash=type_hash, definition=definition)
            decoders: Dict[int, Any] = {}
            factory = DecoderFactory()
            last_ns = None
            static_written = False
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                if channel.topic in (TF_TOPIC, TF_STATIC_TOPIC):
                    continue
                if not static_written:
                    writer.write(TF_STATIC_TOPIC, encode(static), message.log_time)
                    static_written = True
                writer.write(channel.topic, message.data, message.log_time,
                             message.publish_time)
                if channel.topic != JOINT_STATES_TOPIC:
                    continue
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                state = decoders[schema.id](message.data)
                stamp_ns = _header_ns(state)
                if last_ns is not None and stamp_ns <= last_ns:
                    continue
                last_ns = stamp_ns
                tf = tf_message(kin, stamp_ns, list(state.name), list(state.position))
                if count == 0:
                    frames |= {t['child_frame_id'] for t in tf['transforms']}
                writer.write(TF_TOPIC, encode(tf), message.log_time, message.publish_time)
                count += 1
        writer.close()
        os.replace(writer.mcap_path, path)
        os.replace(writer.metadata_path, os.path.join(bag_dir, 'metadata.yaml'))
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return TfResult(count, len(static['transforms']), sorted(frames),
                    time.monotonic() - start)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``impact_qp bag-tf BAG``."""
    parser = argparse.ArgumentParser(
        prog='impact_qp bag-tf', description='write /tf and /tf_static (Pinocchio forward '
        'kinematics of /joint_states, URDF of /robot_description) into a bag')
    parser.add_argument('bag', help='bag directory (metadata.yaml and one <name>_0.mcap)')
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        result = add_tf(args.bag)
    except (ImpactQPError, OSError) as exc:
        print(f'impact_qp bag-tf: error: {exc}', file=sys.stderr)
        return 1
    print(f'{args.bag}: /tf {result.tf_messages} messages, /tf_static '
          f'{result.static_transforms} transforms, frames {", ".join(result.frames)} '
          f'({result.seconds:.2f} s)')
    return 0
