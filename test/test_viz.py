# SPDX-License-Identifier: BSD-3-Clause
"""The viewers' data: mesh URIs, the markers against the world, /tf against Pinocchio, the
TFMessage schema and hash, and the video's frames."""

import json
from pathlib import Path
import sys

import numpy as np
import pytest
from viz_bag import write_direct_bag

from impact_qp.viz import urdf as U
from impact_qp.viz.markers import (MarkerBuilder, NS_FORCE, NS_IMPULSE, NS_LINKS, NS_POINT,
                                   NS_WALL, predicted_impulsive_force)

ROOT = Path(__file__).resolve().parents[1]

# `ros2 topic info -v /tf` of any Jazzy node publishing TF gives this hash.
TF_MESSAGE_HASH = 'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'


def _share(type_name):
    package, _, name = type_name.split('/')
    for entry in sys.path + [sys.prefix]:
        path = Path(entry) / 'share' / package / 'msg' / f'{name}.json'
        if path.is_file():
            return json.loads(path.read_text())
    pytest.skip(f'no installed type description of {type_name}')


def test_rihs01_reproduces_the_installed_hashes_and_gives_tfmessage_its_own():
    from impact_qp.viz.tf_message import (rihs01, tf_message_definition,
                                          tf_message_type_hash)
    for type_name in ('visualization_msgs/msg/MarkerArray', 'geometry_msgs/msg/TransformStamped',
                      'sensor_msgs/msg/JointState'):
        installed = _share(type_name)
        assert rihs01(installed['type_description_msg']) == \
            installed['type_hashes'][0]['hash_string'], type_name
    assert tf_message_type_hash() == TF_MESSAGE_HASH
    text = tf_message_definition()
    assert text.startswith('geometry_msgs/TransformStamped[] transforms\n\n' + '=' * 80 +
                           '\nMSG: geometry_msgs/TransformStamped\n')
    for nested in ('geometry_msgs/Transform', 'geometry_msgs/Vector3',
                   'geometry_msgs/Quaternion', 'std_msgs/Header', 'builtin_interfaces/Time'):
        assert f'\nMSG: {nested}\n' in text


def test_viewer_uris_go_back_to_the_files():
    root = U._erd_root()
    if root is None:
        pytest.skip('example-robot-data not installed')
    from impact_qp.core.robots import prepared_urdf_text, resolve_robot
    text = prepared_urdf_text(resolve_robot('ur5'))
    viewer = U.viewer_urdf(text)
    meshes = U.mesh_files(viewer)
    assert meshes and all(m.startswith('package://example-robot-data/robots/ur_description/')
                          for m in meshes)
    assert U.mesh_files(U.local_urdf(viewer)) == U.mesh_files(text)
    other = str(Path(__file__).resolve())
    assert U.viewer_uri(other, root) == 'file://' + other
    assert U.local_path('file://' + other) == other


@pytest.fixture(scope='module')
def world():
    from sim_bridge.world import SimWorld, WorldConfig
    w = SimWorld(WorldConfig(robot='ur5', wall_distance=0.0))
    yield w
    w.close()


def _by_ns(markers):
    out = {}
    for m in markers:
        out.setdefault(m.ns, []).append(m)
    return out


def _position(m):
    return np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])


def _quat(m):
    o = m.pose.orientation
    return (o.x, o.y, o.z, o.w)


def test_markers_show_the_world_as_the_simulator_has_it(world):
    from sim_bridge.scene import SceneReader
    world.reset(wall_distance=0.0)
    n = world.n
    push = 20.0
    for _ in range(40):     # push the wall with 20 N through the tip
        tau = world.gravity_torques() - world.contact_jacobian().T @ (n * push)
        world.step(tau, 5)
    assert world.in_contact
    scene = SceneReader(world)
    builder = MarkerBuilder(scene.tree.visuals, force_scale=0.01)
    by_ns = _by_ns(builder.markers(scene.state()))
    p = world._p
    # the wall: the cube at the body's pose, its face through the world's wall point
    wall = by_ns[NS_WALL][0]
    centre, quat = p.getBasePositionAndOrientation(world.wall, physicsClientId=world._cid)
    assert np.allclose(_position(wall), centre, atol=1e-12)
    R = U.quaternion_matrix(_quat(wall))
    assert np.allclose(R[:, 0], n, atol=1e-12)
    face = _position(wall) + wall.scale.x / 2.0 * R[:, 0]
    assert abs(float(n @ (face - world.wall_face_point))) < 1e-12
    assert (wall.scale.y, wall.scale.z) == (world.config.wall_size, world.config.wall_size)
    # the contact point and the measured force
    point = by_ns[NS_POINT][0]
    assert np.allclose(_position(point), world.contact_point(), atol=1e-12)
    assert (point.color.r, point.color.g) == pytest.approx((1.0, 0.1))     # red: touching
    arrow = by_ns[NS_FORCE][0]
    force, _ = world.contact_wrench()
    assert abs(float(n @ force) - push) < 0.05 * push
    start, end = (np.array([q.x, q.y, q.z]) for q in arrow.points)
    assert np.allclose(start, world.contact_point(), atol=1e-12)
    assert np.allclose(end - start, 0.01 * force, atol=1e-12)
    assert by_ns[NS_IMPULSE][0].action == arrow.DELETE          # no prediction given
    # every visual of every link, at the link frame pybullet has (UR5 visuals: no origin)
    links = by_ns[NS_LINKS]
    assert len(links) == len(scene.tree.visuals) == 8
    for marker, visual in zip(links, scene.tree.visuals):
        index = scene.link_index[visual.link]
        if index < 0:
            pose = (np.zeros(3), (0.0, 0.0, 0.0, 1.0))
        else:
            state = p.getLinkState(world.robot, index, computeForwardKinematics=1,
                                   physicsClientId=world._cid)
            quat = np.array(state[5]) / np.linalg.norm(state[5])    # pybullet's: float32
            pose = (np.array(state[4]), quat)
        assert np.allclose(_position(marker), pose[0], atol=1e-9), visual.link
        assert np.allclose(U.quaternion_matrix(_quat(marker)), U.quaternion_matrix(pose[1]),
                           atol=1e-9), visual.link
        if visual.kind == 'mesh':
            assert marker.type == marker.MESH_RESOURCE
            assert U.local_path(marker.mesh_resource)     # a viewer on this machine finds it
    tip = links[-1]
    assert tip.type == tip.SPHERE and tip.scale.x == pytest.approx(2 * world.config.tip_radius)


def test_predicted_impulse_arrow_is_the_controllers_prediction(world):
    J = world.contact_jacobian()
    f_bar = np.array([-3.0, 40.0, 5.0])
    status = {'t': 0.0, 'status': 'ok', 'phase': 'approach',
              'joints': list(reversed(world.joint_names)),
              'predicted_dtau': list(reversed((J.T @ f_bar).tolist()))}
    assert np.allclose(predicted_impulsive_force(status, world.joint_names, J), f_bar,
                       atol=1e-9)
    assert predicted_impulsive_force(dict(status, phase='contact'), world.joint_names, J) \
        is None
    assert predicted_impulsive_force(dict(status, status='fallback:qp'), world.joint_names,
                                     J) is None
    # the arrow: the impulse F̄ δt from the contact point, impulse_scale m per N s
    from sim_bridge.scene import SceneReader
    scene = SceneReader(world)
    impulse = f_bar * 0.005
    markers = MarkerBuilder(scene.tree.visuals, impulse_scale=0.2).markers(
        scene.state(impulse))
    arrow = _by_ns(markers)[NS_IMPULSE][0]
    start, end = (np.array([q.x, q.y, q.z]) for q in arrow.points)
    assert arrow.action == arrow.ADD
    assert np.allclose(start, world.contact_point(), atol=1e-12)
    assert np.allclose(end - start, 0.2 * impulse, atol=1e-12)
    assert 'predicted impulse 0.20 N s' in _by_ns(markers)['label'][0].text


@pytest.fixture(scope='module')
def direct_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp('viz') / 'bag'
    info = write_direct_bag(bag, duration=1.0, wall_distance=0.06)
    from impact_qp.viz.bag_tf import add_tf
    result = add_tf(str(bag))
    assert result.tf_messages == len(info['states'])
    return bag, info


def test_tf_in_the_bag_is_pinocchios_forward_kinematics(direct_bag):
    import pinocchio as pin
    from rosbags.highlevel import AnyReader
    bag, info = direct_bag
    dynamic, static = [], []
    with AnyReader([bag]) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert topics['/tf'].msgtype == topics['/tf_static'].msgtype == 'tf2_msgs/msg/TFMessage'
        assert topics['/tf'].digest == TF_MESSAGE_HASH
        for connection, _t, raw in reader.messages(connections=[topics['/tf'],
                                                                topics['/tf_static']]):
            msg = reader.deserialize(raw, connection.msgtype)
            (dynamic if connection.topic == '/tf' else static).append(msg)
    assert len(static) == 1 and len(dynamic) == len(info['states'])
    tree = U.parse_urdf(info['urdf'])
    frames = {t.child_frame_id for m in static + dynamic for t in m.transforms} | \
        {t.header.frame_id for m in static + dynamic for t in m.transforms}
    assert set(tree.links) <= frames
    # one joint state in the approach: the chain world -> tip against Pinocchio's FK
    k = len(info['states']) // 2
    stamp_ns, q = info['states'][k]
    msg = dynamic[k]
    assert msg.transforms[0].header.stamp.sec * 10 ** 9 + \
        msg.transforms[0].header.stamp.nanosec == stamp_ns
    edges = {t.child_frame_id: t for t in static[0].transforms + msg.transforms}

    def placement(frame):
        if frame == tree.root:
            return pin.SE3.Identity()
        t = edges[frame]
        r, v = t.transform.rotation, t.transform.translation
        local = pin.SE3(pin.Quaternion(r.w, r.x, r.y, r.z).matrix(), np.array([v.x, v.y, v.z]))
        return placement(t.header.frame_id) * local

    model = pin.buildModelFromXML(info['urdf'])
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q))
    for frame in ('impact_qp_tip', 'forearm_link', 'tool0'):
        expected = data.oMf[model.getFrameId(frame)]
        got = placement(frame)
        assert np.abs(got.translation - expected.translation).max() < 1e-9, frame
        assert np.abs(got.rotation - expected.rotation).max() < 1e-9, frame


def test_the_rewritten_bag_keeps_everything_and_mcap_reads_it(direct_bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    bag, info = direct_bag
    counts = {}
    with open(next(bag.glob('*.mcap')), 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _s, channel, _m, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == '/tf_static':
                assert {t.child_frame_id for t in msg.transforms} >= {'tool0', 'impact_qp_tip'}
    n = len(info['states'])
    assert counts['/joint_states'] == counts['/tf'] == n
    assert counts['/robot_description'] == counts['/tf_static'] == 1
    assert counts['/impact_qp/markers'] == 30       # 1 s of sim time at 30 Hz
    assert counts['/sim_bridge/impacts'] == len(info['impacts'])
    meta = (bag / 'metadata.yaml').read_text()
    assert 'tf2_msgs/msg/TFMessage' in meta and 'transient_local' in meta


def test_frame_times_slow_down_around_each_impact():
    from impact_qp.viz.render import frame_times, RenderOptions
    times, slowed = frame_times(0.0, 3.0, [1.0], RenderOptions())
    assert slowed.sum() == pytest.approx(0.3 * 150, abs=2)
    assert (~slowed).sum() == pytest.approx(2.7 * 30, abs=2)
    assert np.allclose(np.diff(times[slowed]), 1 / 150)
    # the defaults of docs/visualize.md: 30 fps, 5x slower from 0.1 s before to 0.2 s after
    assert times[slowed].min() == pytest.approx(0.9, abs=1 / 150)


def test_video_frames_show_the_arm_reach_the_wall(direct_bag, tmp_path):
    import imageio_ffmpeg
    from PIL import Image
    from impact_qp.viz.render import (read_replay, render, RenderOptions, SceneRenderer)
    bag, info = direct_bag
    tip_impacts = [ev['t_s'] for ev in info['impacts'] if ev['tip_impact']]
    assert tip_impacts
    replay = read_replay(str(bag))
    assert replay.impacts_t == pytest.approx([ev['t_s'] for ev in info['impacts']])
    opts = RenderOptions(max_frames=10, jobs=1)
    scene = SceneRenderer(replay, opts)
    try:
        masks = []
        for t in np.linspace(0.0, tip_impacts[0], 10):
            _rgb, seg = scene.image(float(t), segmentation=True)
            masks.append(seg)
        robot, wall = scene.robot, scene.wall
    finally:
        scene.close()
    first, hit = masks[0], masks[-1]
    assert (first == robot).sum() > 2000 and (first == wall).sum() > 5000
    moved = np.logical_xor(first == robot, hit == robot).sum()
    assert moved > 100, moved                          # the arm's pixels moved
    assert (hit == wall).sum() > 5000                   # the wall is in view at the impact
    video = tmp_path / 'impact.mp4'
    result = render(str(bag), str(video), opts)
    assert result.frames == 10
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert tuple(meta['size']) == (opts.width, opts.height)
    assert sum(1 for _ in reader) == 10
    gif = tmp_path / 'impact.gif'
    render(str(bag), str(gif), RenderOptions(max_frames=4, jobs=1))
    assert Image.open(gif).n_frames == 4


def test_render_and_bag_tf_commands(direct_bag, tmp_path):
    import subprocess
    bag, _info = direct_bag
    env_py = sys.executable
    out = subprocess.run([env_py, '-m', 'impact_qp.cli', 'render', str(bag), '--out',
                          str(tmp_path / 'v.webp'), '--max-frames', '3', '--jobs', '1'],
                         capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / 'v.webp').stat().st_size > 0
    out = subprocess.run([env_py, '-m', 'impact_qp.cli', 'bag-tf', str(tmp_path / 'none')],
                         capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert out.returncode == 1 and 'impact_qp bag-tf: error' in out.stderr
