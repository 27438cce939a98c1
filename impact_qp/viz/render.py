# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp render BAG --out impact.mp4``: a video of a run, from its bag alone.

The bag is replayed in a headless pybullet (``DIRECT``, TinyRenderer: no display, no GPU): the
arm of ``/robot_description`` at the positions of ``/joint_states``, the wall where the
``wall`` marker of ``/impact_qp/markers`` puts it (a square panel of ``wall_view_size``
centred on the approach, the true wall being larger), and a floor. Frames are
``fps`` per second of sim time, ``slow`` times as many from ``slow_before`` s before to
``slow_after`` s after each impact of ``/sim_bridge/impacts`` (played at the same frame rate,
that is slow motion). Each frame carries the sim time, the controller's normal velocity
v_n (``/impact_qp_controller/status``) and the measured normal force f_n = nᵀf (wrench
topic).

The camera looks at the box around the arm and the wall's contact area from the robot's side
of the wall, ``camera_yaw`` degrees off the wall plane and ``camera_pitch`` degrees above.
Written as MP4 (H.264, imageio-ffmpeg's ffmpeg) or, by the file's extension, as an animated
GIF or WebP (Pillow).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError, ImpactQPError
from impact_qp.viz.markers import FORCE_DRAW_MIN_N, MARKERS_TOPIC, NS_POINT, NS_WALL
from impact_qp.viz.urdf import local_urdf, quaternion_matrix

ROBOT_DESCRIPTION_TOPIC = '/robot_description'
JOINT_STATES_TOPIC = '/joint_states'
WRENCH_TOPIC = '/force_torque_sensor_broadcaster/wrench'
STATUS_TOPIC = '/impact_qp_controller/status'
IMPACTS_TOPIC = '/sim_bridge/impacts'
FORMATS = ('.mp4', '.gif', '.webp')
FORCE_SCALE = 0.005     # m/N, the bridge's default marker_force_scale
# A frame is drawn again only if a joint moved more than this since the last one drawn: 5e-4 rad
# moves a point 1 m away by 0.5 mm, a fifth of a pixel of the default view (about 2.5 mm a
# pixel); an arm pressing on the wall hardly moves.
STILL_RAD = 5e-4


@dataclasses.dataclass
class RenderOptions:
    """How the video is made (the ``impact_qp render`` options)."""

    fps: float = 30.0
    slow: float = 5.0
    slow_before: float = 0.1
    slow_after: float = 0.2
    width: int = 640
    height: int = 360
    wall_view_size: float = 0.8
    camera_yaw: float = 12.0
    camera_pitch: float = 12.0
    max_frames: Optional[int] = None
    quality: int = 7
    jobs: Optional[int] = None      # worker processes; None: one per core


@dataclasses.dataclass
class Replay:
    """What the video shows, read from a bag (times in s of sim time, SI units)."""

    urdf: str
    joint_names: List[str]
    js_t: np.ndarray
    js_q: np.ndarray
    wrench_t: np.ndarray
    wrench_f: np.ndarray
    status_t: np.ndarray
    status_vn: np.ndarray
    impacts_t: List[float]
    walls: List[Tuple[float, np.ndarray, Tuple[float, ...], Tuple[float, ...]]]
    normal: np.ndarray
    contact_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    contact_p: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))


def _stamp_s(header) -> float:
    return int(header.stamp.sec) + int(header.stamp.nanosec) * 1e-9


def read_replay(bag_dir: str) -> Replay:
    """The replay of a bag directory (its one MCAP file).

    Raises:
        ConfigurationError: the bag lacks ``/robot_description`` or ``/joint_states``.

    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    files = sorted(f for f in os.listdir(bag_dir) if f.endswith('.mcap'))
    if not files:
        raise ConfigurationError(f'{bag_dir}: no .mcap file')
    urdf = None
    names: List[str] = []
    js_t, js_q, w_t, w_f, s_t, s_vn, impacts, walls = [], [], [], [], [], [], [], []
    c_t, c_p = [], []
    normal = None
    topics = [ROBOT_DESCRIPTION_TOPIC, JOINT_STATES_TOPIC, WRENCH_TOPIC, STATUS_TOPIC,
              IMPACTS_TOPIC, MARKERS_TOPIC]
    with open(os.path.join(bag_dir, files[0]), 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, msg in reader.iter_decoded_messages(topics=topics):
            topic = channel.topic
            if topic == ROBOT_DESCRIPTION_TOPIC:
                urdf = urdf or msg.data
            elif topic == JOINT_STATES_TOPIC:
                if not names:
                    names = list(msg.name)
                if list(msg.name) != names or len(msg.position) != len(names):
                    continue
                js_t.append(_stamp_s(msg.header))
                js_q.append(list(msg.position))
            elif topic == WRENCH_TOPIC:
                w_t.append(_stamp_s(msg.header))
                w_f.append((msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z))
            elif topic == STATUS_TOPIC:
                try:
                    status = json.loads(msg.data)
                    t, vn = float(status['t']), float(status['normal_velocity'])
                except (ValueError, KeyError, TypeError):
                    continue
                if normal is None and status.get('wall_normal'):
                    normal = np.asarray(status['wall_normal'], float)
                s_t.append(t)
                s_vn.append(vn)
            elif topic == IMPACTS_TOPIC:
                try:
                    impacts.append(float(json.loads(msg.data)['t_s']))
                except (ValueError, KeyError, TypeError):
                    continue
            else:
                for marker in msg.markers:
                    if marker.ns == NS_POINT and marker.action == 0:
                        c_t.append(_stamp_s(marker.header))
                        pos = marker.pose.position
                        c_p.append((pos.x, pos.y, pos.z))
                    if marker.ns == NS_WALL and marker.action == 0:
                        p, o, s = marker.pose.position, marker.pose.orientation, marker.scale
                        pose = (np.array([p.x, p.y, p.z]), (o.x, o.y, o.z, o.w),
                                (s.x, s.y, s.z))
                        if not walls or not _same_wall(walls[-1][1:], pose):
                            walls.append((_stamp_s(marker.header),) + pose)
    if not urdf:
        raise ConfigurationError(f'{bag_dir}: no {ROBOT_DESCRIPTION_TOPIC} message; record it '
                                 'from the bridge (impact_qp experiment does)')
    if not js_t:
        raise ConfigurationError(f'{bag_dir}: no {JOINT_STATES_TOPIC} message')
    if normal is None:
        normal = (quaternion_matrix(walls[0][2])[:, 0] if walls
                  else np.array([-1.0, 0.0, 0.0]))
    order = np.argsort(js_t, kind='stable')
    return Replay(urdf, names, np.asarray(js_t)[order], np.asarray(js_q, float)[order],
                  np.asarray(w_t, float), np.asarray(w_f, float).reshape(-1, 3),
                  np.asarray(s_t, float), np.asarray(s_vn, float), sorted(impacts), walls,
                  normal / np.linalg.norm(normal), np.asarray(c_t, float),
                  np.asarray(c_p, float).reshape(-1, 3))


def _same_wall(a, b) -> bool:
    return (np.allclose(a[0], b[0], atol=1e-9) and np.allclose(a[1], b[1], atol=1e-9) and
            np.allclose(a[2], b[2], atol=1e-9))


def frame_times(t0: float, t1: float, impacts: Sequence[float],
                opts: RenderOptions) -> Tuple[np.ndarray, np.ndarray]:
    """Sim times of the frames and whether each is in slow motion.

    Steps of 1/fps s of sim time, 1/(fps slow) within [t_i - slow_before, t_i + slow_after]
    of every impact time t_i.
    """
    windows = [(t - opts.slow_before, t + opts.slow_after) for t in impacts]
    fast, slow_dt = 1.0 / opts.fps, 1.0 / (opts.fps * max(opts.slow, 1.0))
    times, slowed = [], []
    t = t0
    while t <= t1 + 1e-12:
        inside = any(a <= t <= b for a, b in windows)
        times.append(t)
        slowed.append(inside)
        step = slow_dt if inside else fast
        if not inside:
            # do not jump over the start of a window
            ahead = [a for a, _b in windows if t < a < t + step]
            if ahead:
                step = min(ahead) - t
        t += step
        if opts.max_frames is not None and len(times) >= opts.max_frames:
            break
    return np.array(times), np.array(slowed, dtype=bool)


def _latest(times: np.ndarray, t: float) -> int:
    """Index of the last sample at or before t (the first one before it starts)."""
    return max(0, int(np.searchsorted(times, t + 1e-12, side='right')) - 1)


class SceneRenderer:
    """The arm, the wall panel and a floor in a pybullet DIRECT client; frames by
    TinyRenderer."""

    def __init__(self, replay: Replay, opts: RenderOptions) -> None:
        import pybullet
        self.p = p = pybullet
        self.opts = opts
        self.replay = replay
        self.cid = p.connect(p.DIRECT)
        try:
            self._build()
        except Exception:
            self.close()
            raise

    def _build(self) -> None:
        p, cid, replay = self.p, self.cid, self.replay
        text = local_urdf(replay.urdf)
        with tempfile.TemporaryDirectory(prefix='impact_qp_render_') as tmp:
            path = os.path.join(tmp, 'robot.urdf')
            with open(path, 'w') as stream:
                stream.write(text)
            try:
                self.robot = p.loadURDF(path, useFixedBase=True, physicsClientId=cid)
            except p.error as exc:
                raise ConfigurationError("pybullet cannot load the bag's robot description: "
                                         f'{exc}') from exc
        self.joint_index: Dict[str, int] = {}
        for j in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getJointInfo(self.robot, j, physicsClientId=cid)
            self.joint_index[info[1].decode()] = j
        self.columns = [(k, self.joint_index[n]) for k, n in enumerate(replay.joint_names)
                        if n in self.joint_index]
        floor = p.createVisualShape(p.GEOM_BOX, halfExtents=[1.5, 1.5, 0.005],
                                    rgbaColor=[0.82, 0.83, 0.85, 1.0], physicsClientId=cid)
        self.floor = p.createMultiBody(baseVisualShapeIndex=floor,
                                       basePosition=[0.0, 0.0, -0.006], physicsClientId=cid)
        self.wall = None
        self._wall_index: Optional[int] = None
        self._background = None
        self._last = None
        self._camera()

    def _set_wall(self, t: float) -> None:
        p, cid, walls = self.p, self.cid, self.replay.walls
        if not walls:
            return
        index = max((k for k, w in enumerate(walls) if w[0] <= t + 1e-12), default=0)
        if self._wall_index == index:
            return
        centre, quat, size = walls[index][1:]
        side = self.opts.wall_view_size
        half = [size[0] / 2.0, min(size[1], side) / 2.0, min(size[2], side) / 2.0]
        if self.wall is not None:
            p.removeBody(self.wall, physicsClientId=cid)
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=half,
                                    rgbaColor=[0.45, 0.55, 0.72, 1.0], physicsClientId=cid)
        self.wall = p.createMultiBody(baseVisualShapeIndex=shape, basePosition=list(centre),
                                      baseOrientation=list(quat), physicsClientId=cid)
        self._wall_index = index

    def set_time(self, t: float) -> None:
        p, cid, replay = self.p, self.cid, self.replay
        q = replay.js_q[_latest(replay.js_t, t)]
        for column, joint in self.columns:
            p.resetJointState(self.robot, joint, float(q[column]), 0.0, physicsClientId=cid)
        self._set_wall(t)

    def _points(self) -> np.ndarray:
        p, cid = self.p, self.cid
        pts = [np.array(p.getLinkState(self.robot, j, physicsClientId=cid)[4])
               for j in range(p.getNumJoints(self.robot, physicsClientId=cid))]
        pts.append(np.zeros(3))
        return np.array(pts)

    def _camera(self) -> None:
        """View and projection: the box around the arm (start and end) and the wall's
        centre, seen from the robot's side of the wall."""
        p, opts, replay = self.p, self.opts, self.replay
        points = []
        for t in (replay.js_t[0], replay.js_t[-1]):
            self.set_time(t)
            points.append(self._points())
        if replay.walls:
            points.append(np.array([w[1] for w in replay.walls]))
        pts = np.vstack(points)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        target = (lo + hi) / 2.0
        n = replay.normal
        z = np.array([0.0, 0.0, 1.0])
        side = np.cross(n, z)
        if np.linalg.norm(side) < 1e-6:     # a floor or ceiling wall: look along x
            side = np.array([0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        yaw, pitch = math.radians(opts.camera_yaw), math.radians(opts.camera_pitch)
        direction = (math.cos(pitch) * (math.cos(yaw) * -side + math.sin(yaw) * n) +
                     math.sin(pitch) * z)
        fov = 45.0
        radius = max(0.5 * np.linalg.norm(hi - lo), 0.3)
        distance = 0.95 * radius / math.tan(math.radians(fov) / 2.0)
        eye = target + distance * direction
        self.view = p.computeViewMatrix(eye.tolist(), target.tolist(), z.tolist())
        self.projection = p.computeProjectionMatrixFOV(fov, opts.width / opts.height, 0.05,
                                                       distance * 4.0)
        # pybullet's matrices are column-major
        self.clip = (np.reshape(self.projection, (4, 4)).T @ np.reshape(self.view, (4, 4)).T)

    def pixel(self, point: Sequence[float]) -> Optional[Tuple[float, float]]:
        """Image coordinates of a world point (None behind the camera)."""
        x = self.clip @ np.append(np.asarray(point, float), 1.0)
        if x[3] <= 1e-9:
            return None
        return ((x[0] / x[3] + 1.0) / 2.0 * self.opts.width,
                (1.0 - x[1] / x[3]) / 2.0 * self.opts.height)

    def _render(self, segmentation: bool = False):
        p, opts = self.p, self.opts
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _w, _h, rgba, depth, seg = p.getCameraImage(
            opts.width, opts.height, self.view, self.projection, renderer=p.ER_TINY_RENDERER,
            flags=flags, lightDirection=[0.4, -0.6, 1.0], shadow=0, physicsClientId=self.cid)
        shape = (opts.height, opts.width)
        rgb = np.reshape(np.asarray(rgba, dtype=np.uint8), shape + (4,))[..., :3]
        return rgb, np.reshape(np.asarray(depth, dtype=np.float32), shape), \
            (np.reshape(np.asarray(seg), shape) if segmentation else None)

    def _away(self, bodies: Sequence[int]):
        """Move ``bodies`` out of the view; returns their poses to put them back."""
        p, cid = self.p, self.cid
        poses = [p.getBasePositionAndOrientation(b, physicsClientId=cid) for b in bodies]
        for b in bodies:
            p.resetBasePositionAndOrientation(b, [0.0, 0.0, 1e4], [0, 0, 0, 1],
                                              physicsClientId=cid)
        return poses

    def _back(self, bodies: Sequence[int], poses) -> None:
        for b, (position, orientation) in zip(bodies, poses):
            self.p.resetBasePositionAndOrientation(b, position, orientation,
                                                   physicsClientId=self.cid)

    def image(self, t: float, segmentation: bool = False):
        """RGB (H, W, 3) uint8 at sim time t, and the segmentation mask (body ids) when
        asked.

        The floor and the wall change only at a reset: they are drawn once (colour and
        depth), and each frame draws the arm alone and keeps its pixels where it is nearer
        than them (a fill of the large wall and floor costs as much as the arm's meshes).
        While no joint moves by more than ``STILL_RAD``, the last picture is returned.
        """
        self.set_time(t)
        if segmentation:
            rgb, _depth, seg = self._render(True)
            return rgb, seg
        q = self.replay.js_q[_latest(self.replay.js_t, t)]
        last = self._last
        if last is not None and last[0] == self._wall_index and \
                np.max(np.abs(q - last[1]), initial=0.0) <= STILL_RAD:
            return last[2]      # the arm has not moved: the same picture
        statics = [b for b in (self.floor, self.wall) if b is not None]
        if self._background is None or self._background[0] != self._wall_index:
            poses = self._away([self.robot])
            rgb, depth, _ = self._render()
            self._back([self.robot], poses)
            self._background = (self._wall_index, rgb, depth)
        _index, bg_rgb, bg_depth = self._background
        poses = self._away(statics)
        rgb, depth, _ = self._render()
        self._back(statics, poses)
        arm = depth < np.minimum(bg_depth, 1.0)
        image = np.where(arm[..., None], rgb, bg_rgb)
        self._last = (self._wall_index, q.copy(), image)
        return image

    def close(self) -> None:
        try:
            self.p.disconnect(physicsClientId=self.cid)
        except Exception:   # noqa: B902 - already gone
            pass


def draw_force(rgb: np.ndarray, scene: SceneRenderer, t: float,
               scale: float = FORCE_SCALE) -> np.ndarray:
    """The measured force at sim time t as a red arrow from the contact point (``scale``
    m/N, as the markers draw it); the image unchanged below 0.5 N or without markers."""
    replay = scene.replay
    if not replay.wrench_t.size or not replay.contact_t.size:
        return rgb
    force = replay.wrench_f[_latest(replay.wrench_t, t)]
    if np.linalg.norm(force) < FORCE_DRAW_MIN_N:
        return rgb
    start = replay.contact_p[_latest(replay.contact_t, t)]
    a, b = scene.pixel(start), scene.pixel(start + scale * force)
    if a is None or b is None:
        return rgb
    from PIL import Image, ImageDraw
    image = Image.fromarray(rgb)
    draw = ImageDraw.Draw(image)
    width = max(2, scene.opts.height // 90)
    d = np.subtract(b, a)
    length = float(np.hypot(*d))
    if length < 1.0:
        return rgb
    u = d / length
    head = min(length, 5.0 * width)
    base = np.asarray(b) - head * u
    normal = np.array([-u[1], u[0]]) * head * 0.5
    draw.line([tuple(a), tuple(base)], fill=(220, 25, 25), width=width)
    draw.polygon([tuple(b), tuple(base + normal), tuple(base - normal)], fill=(220, 25, 25))
    return np.asarray(image)


def frame_image(scene: SceneRenderer, t: float) -> np.ndarray:
    """The rendered scene at sim time t with the force arrow."""
    return draw_force(scene.image(t), scene, t)


class Overlay:
    """The text drawn on each frame (Pillow)."""

    def __init__(self, height: int) -> None:
        from PIL import ImageFont
        size = max(12, height // 24)
        try:
            self.font = ImageFont.load_default(size=size)
        except TypeError:   # Pillow without FreeType: the fixed bitmap font
            self.font = ImageFont.load_default()
        self.line = int(size * 1.3)

    def draw(self, rgb: np.ndarray, lines: Sequence[str], corner: str = '') -> np.ndarray:
        from PIL import Image, ImageDraw
        image = Image.fromarray(rgb)
        draw = ImageDraw.Draw(image, 'RGBA')
        width = max(draw.textlength(line, font=self.font) for line in lines)
        pad = self.line // 3
        draw.rectangle([0, 0, width + 3 * pad, len(lines) * self.line + 2 * pad],
                       fill=(20, 20, 28, 170))
        for k, line in enumerate(lines):
            draw.text((pad * 1.5, pad + k * self.line), line, font=self.font,
                      fill=(255, 255, 255, 255))
        if corner:
            w = draw.textlength(corner, font=self.font)
            x = image.width - w - 3 * pad
            draw.rectangle([x, 0, image.width, self.line + 2 * pad], fill=(170, 30, 30, 190))
            draw.text((x + pad * 1.5, pad), corner, font=self.font, fill=(255, 255, 255, 255))
        return np.asarray(image)


def overlay_lines(replay: Replay, t: float) -> List[str]:
    """Sim time, v_n and f_n at sim time t."""
    lines = [f't = {t:6.3f} s (sim)']
    if replay.status_t.size:
        lines.append(f'v_n = {replay.status_vn[_latest(replay.status_t, t)]:+.3f} m/s')
    if replay.wrench_t.size:
        f = replay.wrench_f[_latest(replay.wrench_t, t)]
        lines.append(f'f_n = {float(replay.normal @ f):6.1f} N')
    return lines


@dataclasses.dataclass
class RenderResult:
    path: str
    frames: int
    slow_frames: int
    seconds: float


def _writer(path: str, opts: RenderOptions):
    """A function taking one RGB frame, and one finishing the file."""
    ext = os.path.splitext(path)[1].lower()
    if ext == '.mp4':
        import imageio_ffmpeg
        gen = imageio_ffmpeg.write_frames(
            path, (opts.width, opts.height), fps=opts.fps, codec='libx264',
            pix_fmt_out='yuv420p', quality=opts.quality, macro_block_size=8,
            output_params=['-movflags', '+faststart'])
        gen.send(None)
        return (lambda rgb: gen.send(np.ascontiguousarray(rgb))), gen.close
    frames: List[Any] = []

    def add(rgb: np.ndarray) -> None:
        from PIL import Image
        frames.append(Image.fromarray(rgb))

    def finish() -> None:
        if not frames:
            return
        kwargs = dict(save_all=True, append_images=frames[1:],
                      duration=int(round(1000.0 / opts.fps)), loop=0)
        if ext == '.webp':
            kwargs['quality'] = 80
        frames[0].save(path, **kwargs)
    return add, finish


def render(bag_dir: str, out: str, opts: Optional[RenderOptions] = None,
           replay: Optional[Replay] = None) -> RenderResult:
    """Write the video of the bag at ``bag_dir`` to ``out`` (.mp4, .gif or .webp)."""
    opts = opts or RenderOptions()
    start = time.monotonic()
    ext = os.path.splitext(out)[1].lower()
    if ext not in FORMATS:
        raise ConfigurationError(f'{out}: the video must end in {", ".join(FORMATS)}')
    if opts.width % 8 or opts.height % 8:
        raise ConfigurationError(f'frame size {opts.width}x{opts.height}: both must be '
                                 'multiples of 8')
    replay = replay or read_replay(bag_dir)
    times, slowed = frame_times(float(replay.js_t[0]), float(replay.js_t[-1]),
                                replay.impacts_t, opts)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    overlay = Overlay(opts.height)
    add, finish = _writer(out, opts)
    corner = f'slow motion {opts.slow:g}x'
    try:
        for t, slow, rgb in zip(times, slowed, _images(replay, opts, times)):
            add(overlay.draw(rgb, overlay_lines(replay, float(t)), corner if slow else ''))
    finally:
        finish()
    return RenderResult(out, len(times), int(slowed.sum()), time.monotonic() - start)


_WORKER: Dict[str, SceneRenderer] = {}


def _init_worker(replay: Replay, opts: RenderOptions) -> None:
    _WORKER['scene'] = SceneRenderer(replay, opts)


def _worker_image(t: float) -> np.ndarray:
    return frame_image(_WORKER['scene'], t)


def _images(replay: Replay, opts: RenderOptions, times: np.ndarray):
    """The frames' images in order: rendered here, or by ``opts.jobs`` worker processes
    (each with its own pybullet client; frames are independent)."""
    jobs = min(int(opts.jobs or os.cpu_count() or 1), max(1, len(times) // 8))
    if jobs <= 1:
        scene = SceneRenderer(replay, opts)
        try:
            for t in times:
                yield frame_image(scene, float(t))
        finally:
            scene.close()
        return
    import multiprocessing
    import threading
    # fork: no re-import of the caller's main module and an instant start; spawn when the
    # caller runs other Python threads (a fork copies only the calling one)
    context = multiprocessing.get_context(
        'fork' if threading.active_count() == 1 else 'spawn')
    with context.Pool(jobs, initializer=_init_worker, initargs=(replay, opts)) as pool:
        yield from pool.imap(_worker_image, [float(t) for t in times], chunksize=2)


def build_parser() -> argparse.ArgumentParser:
    d = RenderOptions()
    parser = argparse.ArgumentParser(
        prog='impact_qp render', description='a video of a run from its bag: the arm, the '
        'wall, sim time, normal velocity and force, slow motion around each impact')
    parser.add_argument('bag', help='bag directory')
    parser.add_argument('--out', required=True, help='video file: .mp4, .gif or .webp')
    parser.add_argument('--fps', type=float, default=d.fps,
                        help=f'frames per second of sim time (default {d.fps:g})')
    parser.add_argument('--slow', type=float, default=d.slow,
                        help=f'slow-motion factor around each impact; 1 = none '
                        f'(default {d.slow:g})')
    parser.add_argument('--slow-before', type=float, default=d.slow_before,
                        help=f'slow motion from this long before an impact [s] '
                        f'(default {d.slow_before:g})')
    parser.add_argument('--slow-after', type=float, default=d.slow_after,
                        help=f'... to this long after it [s] (default {d.slow_after:g})')
    parser.add_argument('--size', default=f'{d.width}x{d.height}',
                        help=f'frame size WxH, multiples of 8 (default {d.width}x{d.height})')
    parser.add_argument('--max-frames', type=int, help='stop after this many frames')
    parser.add_argument('--jobs', type=int, help='rendering processes (default: one per '
                        'core)')
    return parser


def options_from_args(args) -> RenderOptions:
    try:
        width, height = (int(v) for v in args.size.lower().split('x'))
    except ValueError:
        raise ConfigurationError(f'--size {args.size!r}: expected WxH, e.g. 640x360')
    if args.fps <= 0 or args.slow < 1 or args.slow_before < 0 or args.slow_after < 0:
        raise ConfigurationError('--fps must be > 0, --slow >= 1, --slow-before and '
                                 '--slow-after >= 0')
    return RenderOptions(fps=args.fps, slow=args.slow, slow_before=args.slow_before,
                         slow_after=args.slow_after, width=width, height=height,
                         max_frames=args.max_frames, jobs=args.jobs)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``impact_qp render BAG --out FILE``."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        result = render(args.bag, args.out, options_from_args(args))
    except (ImpactQPError, OSError) as exc:
        print(f'impact_qp render: error: {exc}', file=sys.stderr)
        return 1
    print(f'{result.path}: {result.frames} frames ({result.slow_frames} in slow motion), '
          f'{result.seconds:.1f} s')
    return 0
