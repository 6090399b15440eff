"""Ingest ROS 1 and ROS 2 bags (``selfmodel ingest --format rosbag``), read with ``rosbags``.

No ROS install is needed: the pure-Python ``rosbags`` library (``pip install selfmodel[ros]``)
reads ROS 1 ``.bag`` files and ROS 2 bags (a folder with ``metadata.yaml``, or a bare
``.mcap`` / ``.db3`` file; sqlite3 and mcap storage, compressed or not).

What is read:

``sensor_msgs/JointState``
    The joint readings. Each message naming all of the robot's active joints is one reading
    (names the robot lacks are ignored; a recording that never names one of the robot's
    joints is refused, naming it). Readings with NaN positions are ignored and counted.
depth ``sensor_msgs/Image`` + ``sensor_msgs/CameraInfo``
    ``16UC1`` (or ``mono16``) in millimetres, or ``32FC1`` in metres (REP 118); 0 or NaN is
    missing. The CameraInfo beside each image topic (``<namespace>/camera_info``, or any
    with the same frame) gives the pinhole intrinsics, in the ROS/OpenCV convention (pixel
    (u, v) samples image point (u, v) of K); the images must be rectified (no distortion)
    and have square pixels. The images are fused by the simulator's own code path.
``sensor_msgs/PointCloud2``
    ``x, y, z`` (float32 or float64; optional ``normal_x, normal_y, normal_z``), in the frame
    its header names. NaN points (unorganized returns) are dropped.
``/tf_static`` (``tf2_msgs/TFMessage``)
    The camera extrinsics: the static chain from each image's or cloud's ``frame_id`` (for
    images: the optical frame, z forward, x right, y down) to the world frame, the robot's
    base (``world_frame``, default the URDF's root link). Or a rig file (``rig``, the JSON of
    :class:`~selfmodel.collect.RigConfig`) whose cameras are the frame topics, in order.

Time sync. Every message is placed at its header stamp (the bag's receive time when the
stamp is zero). A pose is one joint reading and, for each camera, the frame nearest to it in
time within ``sync_tolerance_s``; frames are taken in time order, and each one not yet used
opens a pose at the reading that gathers the most cameras within the tolerance (ties: the
smallest total time offset). A frame with no reading within the tolerance is skipped and
counted, never matched to a farther one. For stop-and-go recordings, poses whose joints move
faster than ``max_joint_speed_rad_s`` and poses that moved less than ``min_joint_change_rad``
since the last kept one can be dropped (counted too).

Table and background: the scene bounds clip the background, and a RANSAC plane fit
(:mod:`selfmodel.collect.table`) removes the table with the isolated points its depth noise
lifts out of it; a fit that would remove most of the body is refused with the reason.

The bag is read twice: once to index, sync and fit the table (joint states, the frames'
headers, ``/tf_static``, the CameraInfo and 16 poses' frames), then frame by frame, in bag
order, as the poses are fused.
"""

from __future__ import annotations

import os
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..collect.fusion import DepthView, cloud_normals, fuse_clouds, fuse_depth_views, voxel_pick
from ..collect.rig import PIXEL_CENTER_OFFSET, FusionConfig, RigConfig, backproject
from ..collect.table import TableConfig, TablePlane, check_body, fit_table, pool_points, stragglers
from ..errors import SelfModelError
from ..robots import Robot
from .format import MANIFEST, Dataset, read_manifest
from .ingest_depth import parse_camera
from .ingest_job import ingest_recording, scene_bounds
from .normals import orient_outward

#: Depth image encodings: numpy dtype and metres per unit (REP 118).
DEPTH_ENCODINGS: dict[str, tuple[str, float]] = {"16UC1": ("u2", 0.001), "mono16": ("u2", 0.001), "32FC1": ("f4", 1.0)}
#: PointCloud2 field datatypes (sensor_msgs/PointField) that may hold coordinates.
POINT_FIELD_TYPES = {7: "f4", 8: "f8"}
JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINT_CLOUD = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


@dataclass(frozen=True)
class RosbagConfig:
    """How a bag becomes poses."""

    sync_tolerance_s: float = 0.01
    """Largest time between a frame and the joint reading it is paired with, seconds."""
    world_frame: str | None = None
    """The tf frame of the robot's base, the dataset's world frame (None: the URDF's root link)."""
    rig: str | None = None
    """A rig JSON file whose cameras give the frame topics' poses (in topic order) instead of /tf_static."""
    topics: tuple[str, ...] = ()
    """Depth image or PointCloud2 topics to use, in this order (empty: every depth image topic,
    or every PointCloud2 topic, sorted by name)."""
    joint_topic: str | None = None
    """The JointState topic (None: every JointState topic)."""
    max_joint_speed_rad_s: float | None = None
    """Keep only poses whose joints move slower than this at their reading (from the readings
    before and after it), rad/s; None keeps moving poses too."""
    min_joint_change_rad: float = 0.0
    """Keep a pose only when some joint moved at least this much since the last kept pose
    (0 keeps every pose). With ``max_joint_speed_rad_s`` (e.g. 0.02 and 0.01): one pose per
    stop of a stop-and-go recording."""
    table: TableConfig = field(default_factory=TableConfig)
    """Finding and removing the table plane."""

    def validate(self) -> None:
        if not (self.sync_tolerance_s >= 0 and np.isfinite(self.sync_tolerance_s)):
            raise SelfModelError(f"--sync-tolerance-s must be a number of seconds >= 0; got {self.sync_tolerance_s}")
        if not (self.min_joint_change_rad >= 0 and np.isfinite(self.min_joint_change_rad)):
            raise SelfModelError(f"--min-joint-change-rad must be >= 0; got {self.min_joint_change_rad}")
        v = self.max_joint_speed_rad_s
        if v is not None and not (v > 0 and np.isfinite(v)):
            raise SelfModelError(f"--max-joint-speed-rad-s must be a positive number; got {v}")
        if len(set(self.topics)) != len(self.topics):
            raise SelfModelError(f"--topics names a topic twice: {' '.join(self.topics)}")
        self.table.validate()


@dataclass(frozen=True)
class Frame:
    """One depth image or cloud message of the bag."""

    topic: str
    conn_id: int
    bag_ns: int
    """The bag's receive time (where the message is stored)."""
    dup: int
    """Index among this connection's messages with the same receive time."""
    stamp_ns: int
    """Header stamp (the receive time when the stamp is zero)."""


@dataclass
class BagPose:
    """One pose of a bag: a joint reading and the frames paired with it."""

    label: str
    """How messages name the pose."""
    joints_rad: np.ndarray
    """(dof,) the joint reading, in the robot's joint order."""
    time_ns: int
    """The joint reading's stamp."""
    frames: dict[str, Frame]
    """Frame topic -> its frame."""
    ee_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    """Unknown in a bag: NaN."""


@dataclass
class FrameSource:
    """One frame topic (a camera): its kind, frame and pose in the world."""

    topic: str
    kind: str
    """'depth' or 'cloud'."""
    frame_id: str
    T_world_frame: np.ndarray
    """(4, 4) frame-to-world transform."""
    camera: Any = None
    """For depth: the :class:`~selfmodel.data.ingest_depth.IngestCamera` (intrinsics + extrinsics)."""
    record: dict = field(default_factory=dict)
    """What the manifest stores about it."""

    @property
    def viewpoint_m(self) -> np.ndarray | None:
        """Where the frame was seen from; None for a cloud given in the world frame."""
        return None if self.kind == "cloud" and self.record.get("in_world_frame") else self.T_world_frame[:3, 3]


# ----------------------------------------------------------------------------------------
# messages
# ----------------------------------------------------------------------------------------
def _get(msg: Any, *names: str) -> Any:
    """A field under its ROS 2 or ROS 1 name (``k`` / ``K``)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise SelfModelError(f"a {getattr(msg, '__msgtype__', 'message')} lacks the field {names[0]}")


def stamp_ns(msg: Any) -> int:
    """The header stamp in nanoseconds (0 when unset)."""
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def frame_name(name: str) -> str:
    """A tf frame name without ROS 1's leading slash."""
    return str(name).lstrip("/")


def depth_from_image(msg: Any, where: str) -> np.ndarray:
    """A depth ``sensor_msgs/Image`` as (height, width) metres (0 or NaN where missing)."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise SelfModelError(
            f"{where}: image encoding {enc!r} is not depth; depth images are 16UC1 (millimetres) or 32FC1 (metres)"
        )
    kind, scale = DEPTH_ENCODINGS[enc]
    dt = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h < 1 or w < 1 or step < w * dt.itemsize or len(data) < step * h:
        raise SelfModelError(
            f"{where}: a {w} x {h} {enc} image needs {step} >= {w * dt.itemsize} bytes a row and "
            f"{step * h} bytes of data; it has step {step} and {len(data)} bytes"
        )
    rows = data[: step * h].reshape(h, step)[:, : w * dt.itemsize]
    a = np.ascontiguousarray(rows).view(dt).reshape(h, w)
    return a.astype(np.float64) * scale


def points_from_cloud(msg: Any, where: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Finite points (N, 3) and normals (N, 3) or None of a ``sensor_msgs/PointCloud2``."""
    fields = {f.name: f for f in msg.fields}
    names = ["x", "y", "z"]
    missing = [c for c in names if c not in fields]
    if missing:
        raise SelfModelError(f"{where}: the cloud lacks the field(s) {', '.join(missing)} (it has {', '.join(fields)})")
    with_normals = all(c in fields for c in ("normal_x", "normal_y", "normal_z"))
    if with_normals:
        names += ["normal_x", "normal_y", "normal_z"]
    order = ">" if msg.is_bigendian else "<"
    formats = []
    for c in names:
        f = fields[c]
        if int(f.datatype) not in POINT_FIELD_TYPES or int(getattr(f, "count", 1)) != 1:
            raise SelfModelError(f"{where}: the cloud's field {c} must be one float32 or float64 (datatype {f.datatype})")
        formats.append(order + POINT_FIELD_TYPES[int(f.datatype)])
    step, w, h = int(msg.point_step), int(msg.width), int(msg.height)
    row_step = int(msg.row_step) or w * step
    try:
        dt = np.dtype({"names": names, "formats": formats, "offsets": [int(fields[c].offset) for c in names],
                       "itemsize": step})
    except ValueError as e:
        raise SelfModelError(f"{where}: the cloud's fields do not fit its point_step {step}: {e}") from None
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if w * h == 0:
        return np.zeros((0, 3)), None
    if row_step < w * step or len(data) < row_step * (h - 1) + w * step:
        raise SelfModelError(f"{where}: the cloud's data ({len(data)} bytes) is shorter than {w} x {h} points of {step} bytes")
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, w * step), strides=(row_step, 1))
    arr = np.ascontiguousarray(rows).view(dt).reshape(-1)
    P = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    N = np.stack([arr["normal_x"], arr["normal_y"], arr["normal_z"]], axis=1).astype(np.float64) if with_normals else None
    ok = np.all(np.isfinite(P), axis=1)
    if N is not None:
        n_ok = ok & np.all(np.isfinite(N), axis=1) & (np.linalg.norm(N, axis=1) > 1e-9)
        N = N[ok] if n_ok[ok].all() else None
    return P[ok], N


def _quat_matrix(q: Any, where: str) -> np.ndarray:
    v = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.all(np.isfinite(v)) or n < 1e-9:
        raise SelfModelError(f"{where}: the rotation quaternion {v.tolist()} is not a rotation")
    x, y, z, w = v / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def transform_matrix(tf: Any, where: str) -> np.ndarray:
    """(4, 4) parent-from-child of a ``geometry_msgs/Transform``."""
    T = np.eye(4)
    T[:3, :3] = _quat_matrix(tf.rotation, where)
    t = np.array([tf.translation.x, tf.translation.y, tf.translation.z], dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise SelfModelError(f"{where}: the translation {t.tolist()} is not finite")
    T[:3, 3] = t
    return T


class StaticTransforms:
    """The static tf tree: chains between any two connected frames."""

    def __init__(self) -> None:
        self.edges: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, parent_T_child)

    def add(self, parent: str, child: str, T: np.ndarray) -> None:
        self.edges[frame_name(child)] = (frame_name(parent), T)

    @property
    def frames(self) -> list[str]:
        return sorted({*self.edges, *(p for p, _ in self.edges.values())})

    def lookup(self, world: str, frame: str) -> np.ndarray | None:
        """world_T_frame, or None when no chain of static transforms joins them."""
        world, frame = frame_name(world), frame_name(frame)
        if world == frame:
            return np.eye(4)
        adj: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
        for child, (parent, T) in self.edges.items():
            adj[parent].append((child, T))
            adj[child].append((parent, np.linalg.inv(T)))
        known = {world: np.eye(4)}
        todo = [world]
        while todo:
            a = todo.pop()
            for b, T_ab in adj[a]:
                if b not in known:
                    known[b] = known[a] @ T_ab
                    todo.append(b)
        return known.get(frame)


# ----------------------------------------------------------------------------------------
# time sync
# ----------------------------------------------------------------------------------------
def match_frames(
    reading_ns: np.ndarray, frames: dict[str, list[Frame]], tolerance_ns: int
) -> tuple[list[tuple[int, dict[str, Frame]]], list[Frame]]:
    """Pair frames with joint readings (see the module's "Time sync").

    ``reading_ns`` (R,) sorted stamps; ``frames`` per topic. Returns the poses as (reading
    index, topic -> frame), in time order, and the frames with no reading within
    ``tolerance_ns``."""
    times = {t: np.array([f.stamp_ns for f in fs], dtype=np.int64) for t, fs in frames.items()}
    order = {t: np.argsort(times[t], kind="stable") for t in frames}
    sorted_t = {t: times[t][order[t]] for t in frames}
    used = {t: np.zeros(len(fs), dtype=bool) for t, fs in frames.items()}

    def nearest_unused(topic: str, at: int) -> int | None:
        ts, o, u = sorted_t[topic], order[topic], used[topic]
        lo = int(np.searchsorted(ts, at - tolerance_ns, "left"))
        hi = int(np.searchsorted(ts, at + tolerance_ns, "right"))
        best, best_dt = None, None
        for k in range(lo, hi):
            if not u[o[k]]:
                dt = abs(int(ts[k]) - at)
                if best_dt is None or dt < best_dt:
                    best, best_dt = int(o[k]), dt
        return best

    everything = sorted(((f.stamp_ns, t, i) for t, fs in frames.items() for i, f in enumerate(fs)))
    poses: list[tuple[int, dict[str, Frame]]] = []
    skipped: list[Frame] = []
    for t_f, topic, i in everything:
        if used[topic][i]:
            continue
        lo = int(np.searchsorted(reading_ns, t_f - tolerance_ns, "left"))
        hi = int(np.searchsorted(reading_ns, t_f + tolerance_ns, "right"))
        if lo >= hi:
            skipped.append(frames[topic][i])
            used[topic][i] = True
            continue
        best = None
        for r in range(lo, hi):
            at = int(reading_ns[r])
            members = {topic: i}
            for other in frames:
                if other != topic:
                    k = nearest_unused(other, at)
                    if k is not None:
                        members[other] = k
            cost = sum(abs(int(times[t][k]) - at) for t, k in members.items())
            key = (-len(members), cost)
            if best is None or key < best[0]:
                best = (key, r, members)
        _, r, members = best
        for t, k in members.items():
            used[t][k] = True
        poses.append((r, {t: frames[t][k] for t, k in members.items()}))
    poses.sort(key=lambda p: (int(reading_ns[p[0]]), min(f.stamp_ns for f in p[1].values())))
    return poses, skipped


# ----------------------------------------------------------------------------------------
# the recording
# ----------------------------------------------------------------------------------------
def _open_reader(path: Path):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise SelfModelError(
            "reading ROS bags needs the rosbags library: pip install 'selfmodel[ros]' (or pip install rosbags)"
        ) from None
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as e:  # rosbags raises several kinds on a bad or foreign file
        raise SelfModelError(f"cannot read the bag {path}: {e}") from None
    return reader


def _check_bag_path(src: Path) -> str:
    if not src.exists():
        raise SelfModelError(f"bag not found: {src}")
    if src.is_dir():
        if not (src / "metadata.yaml").is_file():
            raise SelfModelError(f"{src} is a folder but not a ROS 2 bag (it has no metadata.yaml)")
        return "ros2"
    if src.suffix == ".bag":
        return "ros1"
    if src.suffix in (".mcap", ".db3"):
        return "ros2"
    raise SelfModelError(
        f"{src} is not a bag: give a ROS 1 .bag file, a ROS 2 bag folder (with metadata.yaml), or a ROS 2 .mcap or .db3 file"
    )


class RosbagRecording:
    """``--format rosbag``: a parsed bag (see the module docstring). Holds the bag open until
    :meth:`close`."""

    source = "ingest:rosbag"

    def __init__(self, src: str | os.PathLike, robot: Robot, config: RosbagConfig,
                 bounds_m: tuple[np.ndarray, np.ndarray], seed: int = 0):
        config.validate()
        self.src = Path(src)
        self.bag_kind = _check_bag_path(self.src)
        self.config = config
        self.robot = robot
        self.bounds_m = bounds_m
        self.world_frame = frame_name(config.world_frame or robot.link_names[0])
        self.stamps_from_bag_time = 0
        self.reader = _open_reader(self.src)
        self._stream = None
        try:
            self._parse(robot)
            self._fit_table(np.random.default_rng(np.random.SeedSequence([int(seed), 2])))
        except BaseException:
            self.close()
            raise

    # ----- parsing ------------------------------------------------------------------------
    def _deserialize(self, raw: bytes, msgtype: str, where: str) -> Any:
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as e:
            raise SelfModelError(f"{where}: cannot decode a {msgtype} message: {e}") from None

    def _messages(self, connections, what: str):
        if not connections:  # rosbags reads every message when given none
            return
        try:
            yield from self.reader.messages(connections=connections)
        except SelfModelError:
            raise
        except Exception as e:
            raise SelfModelError(f"cannot read {what} from the bag {self.src}: {e}") from None

    def _stamp(self, msg: Any, bag_ns: int) -> int:
        s = stamp_ns(msg)
        if s > 0:
            return s
        self.stamps_from_bag_time += 1
        return int(bag_ns)

    def _parse(self, robot: Robot) -> None:
        topics = self.reader.topics  # name -> TopicInfo
        self.topic_types = {name: info.msgtype for name, info in topics.items()}
        listing = ", ".join(f"{n} ({t})" for n, t in sorted(self.topic_types.items())) or "none"
        self._listing = listing
        by_type: dict[str, list[str]] = defaultdict(list)
        for name, t in sorted(self.topic_types.items()):
            by_type[t].append(name)
        self.connections = {name: info.connections for name, info in topics.items()}

        # joint readings first: a bag without them is refused before any image is read
        joint_topics = self._joint_topics(by_type)
        self._read_joints(robot, joint_topics)
        self.joint_topics = joint_topics
        self.t0_ns = int(self.reading_ns[0])

        frame_topics, kind = self._frame_topics(by_type)
        self.kind = kind
        self.frame_topics = frame_topics
        frames, firsts = self._read_frames(frame_topics)
        self.sources = self._sources(frame_topics, firsts, by_type)

        tol_ns = int(round(self.config.sync_tolerance_s * 1e9))
        matched, skipped = match_frames(self.reading_ns, frames, tol_ns)
        self.frames_total = sum(len(v) for v in frames.values())
        self.frames_skipped = len(skipped)
        self.skipped_per_topic = dict(Counter(f.topic for f in skipped))
        if not matched:
            near = self._typical_offset_s([f for fs in frames.values() for f in fs])
            raise SelfModelError(
                f"no frame in {self.src} has a joint reading within --sync-tolerance-s {self.config.sync_tolerance_s:g} s "
                f"(all {self.frames_total} skipped; the median distance to the nearest reading is {near:.3f} s): "
                f"check that the joint states and the cameras are stamped by the same clock, or raise the tolerance"
            )
        self.poses: list[BagPose] = []
        self.poses_unmoved = self.poses_moving = 0
        last = None
        speed = self._joint_speed_rad_s()
        for r, members in matched:
            q = self.reading_q[r]
            if self.config.max_joint_speed_rad_s is not None and speed[r] > self.config.max_joint_speed_rad_s:
                self.poses_moving += 1
                continue
            if last is not None and self.config.min_joint_change_rad > 0:
                if float(np.max(np.abs(q - last))) < self.config.min_joint_change_rad:
                    self.poses_unmoved += 1
                    continue
            last = q
            t = int(self.reading_ns[r])
            label = f"{self.src.name} pose {len(self.poses)} (t = {(t - self.t0_ns) / 1e9:.3f} s)"
            self.poses.append(BagPose(label, q.copy(), t, dict(members)))
        if not self.poses:
            raise SelfModelError(
                f"no pose of {self.src} is left: {self.poses_moving} of {len(matched)} were moving faster than "
                f"--max-joint-speed-rad-s {self.config.max_joint_speed_rad_s:g} and {self.poses_unmoved} moved less "
                f"than --min-joint-change-rad since the last kept pose"
            )
        self.cameras_per_pose = dict(sorted(Counter(len(p.frames) for p in self.poses).items()))
        self._needed = {(f.conn_id, f.bag_ns, f.dup) for p in self.poses for f in p.frames.values()}
        self._buffer: dict[tuple[int, int, int], bytes] = {}

    def _joint_speed_rad_s(self) -> np.ndarray:
        """(R,) the fastest joint's speed at each reading, from the readings before and after it."""
        n = len(self.reading_ns)
        if n < 2:
            return np.zeros(n)
        a, b = np.maximum(np.arange(n) - 1, 0), np.minimum(np.arange(n) + 1, n - 1)
        dt = (self.reading_ns[b] - self.reading_ns[a]) / 1e9
        dq = np.abs(self.reading_q[b] - self.reading_q[a]).max(axis=1)
        return np.where(dt > 0, dq / np.where(dt > 0, dt, 1.0), np.where(dq > 0, np.inf, 0.0))

    def _typical_offset_s(self, frames: list[Frame]) -> float:
        """Median time from a frame to its nearest joint reading, seconds."""
        t = np.array([f.stamp_ns for f in frames], dtype=np.int64)
        k = np.searchsorted(self.reading_ns, t)
        after = self.reading_ns[np.minimum(k, len(self.reading_ns) - 1)]
        before = self.reading_ns[np.maximum(k - 1, 0)]
        return float(np.median(np.minimum(np.abs(after - t), np.abs(t - before)))) / 1e9

    def _joint_topics(self, by_type: dict[str, list[str]]) -> list[str]:
        found = by_type.get(JOINT_STATE, [])
        if self.config.joint_topic is not None:
            if self.config.joint_topic not in self.topic_types:
                raise SelfModelError(f"joint topic {self.config.joint_topic} is not in {self.src} (topics: {self._listing})")
            if self.topic_types[self.config.joint_topic] != JOINT_STATE:
                raise SelfModelError(
                    f"joint topic {self.config.joint_topic} holds {self.topic_types[self.config.joint_topic]}, "
                    f"not sensor_msgs/JointState"
                )
            return [self.config.joint_topic]
        if not found:
            raise SelfModelError(
                f"{self.src} has no joint states (no sensor_msgs/JointState topic; topics: {self._listing}): "
                f"record /joint_states with the cameras"
            )
        return found

    def _read_joints(self, robot: Robot, topics: list[str]) -> None:
        wanted = list(robot.joint_names)
        names_seen: set[str] = set()
        stamps, qs = [], []
        partial = nan = messages = 0
        conns = [c for t in topics for c in self.connections[t]]
        for conn, bag_ns, raw in self._messages(conns, "the joint states"):
            messages += 1
            m = self._deserialize(raw, conn.msgtype, conn.topic)
            names = [str(n) for n in m.name]
            pos = np.asarray(m.position, dtype=np.float64).reshape(-1)
            names_seen.update(names)
            index = {n: k for k, n in enumerate(names)}
            if len(pos) != len(names) or any(j not in index for j in wanted):
                partial += 1
                continue
            q = pos[[index[j] for j in wanted]]
            if not np.all(np.isfinite(q)):
                nan += 1
                continue
            stamps.append(self._stamp(m, bag_ns))
            qs.append(q)
        if not qs:
            where = f"the joint states in {self.src} ({', '.join(topics)})"
            if messages == 0:
                raise SelfModelError(f"{where} hold no messages")
            missing = [j for j in wanted if j not in names_seen]
            if missing:
                raise SelfModelError(
                    f"{where} lack the robot's joint(s) {', '.join(missing)}: they name {', '.join(sorted(names_seen)) or 'nothing'}; "
                    f"{robot.name} has {', '.join(wanted)} (rename them in the URDF or give the URDF whose joints the robot publishes)"
                )
            if nan:
                raise SelfModelError(f"{where}: every reading of the robot's joints holds NaN or infinity")
            raise SelfModelError(
                f"{where}: no single message names all of {', '.join(wanted)} with a position each "
                f"(a reading needs every active joint at one instant)"
            )
        order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
        self.reading_ns = np.asarray(stamps, dtype=np.int64)[order]
        self.reading_q = np.stack(qs)[order]
        self.joint_messages = messages
        self.joint_messages_partial = partial
        self.joint_messages_nan = nan
        self.joint_names_ignored = sorted(names_seen - set(wanted))

    def _first_message(self, topic: str) -> tuple[Any, Any, int] | None:
        conns = self.connections[topic]
        for conn, bag_ns, raw in self._messages(conns, topic):
            return conn, self._deserialize(raw, conn.msgtype, topic), bag_ns
        return None

    def _frame_topics(self, by_type: dict[str, list[str]]) -> tuple[list[str], str]:
        if self.config.topics:
            kinds = set()
            for t in self.config.topics:
                if t not in self.topic_types:
                    raise SelfModelError(f"topic {t} is not in {self.src} (topics: {self._listing})")
                ty = self.topic_types[t]
                if ty == POINT_CLOUD:
                    kinds.add("cloud")
                elif ty == IMAGE:
                    first = self._first_message(t)
                    if first is None:
                        raise SelfModelError(f"topic {t} holds no messages")
                    depth_from_image(first[1], t)  # refuses a colour image with the reason
                    kinds.add("depth")
                else:
                    raise SelfModelError(f"topic {t} holds {ty}; --topics takes depth sensor_msgs/Image or sensor_msgs/PointCloud2 topics")
            if len(kinds) > 1:
                raise SelfModelError("--topics mixes depth images and point clouds; ingest one kind at a time")
            return list(self.config.topics), kinds.pop()
        depth = []
        for t in by_type.get(IMAGE, []):
            first = self._first_message(t)
            if first is not None and str(first[1].encoding) in DEPTH_ENCODINGS:
                depth.append(t)
        clouds = by_type.get(POINT_CLOUD, [])
        if depth and clouds:
            raise SelfModelError(
                f"{self.src} has both depth images ({', '.join(depth)}) and point clouds ({', '.join(clouds)}): "
                f"choose the topics with --topics"
            )
        if not depth and not clouds:
            raise SelfModelError(
                f"{self.src} has no depth images (sensor_msgs/Image 16UC1 or 32FC1 with a CameraInfo) and no "
                f"sensor_msgs/PointCloud2 (topics: {self._listing})"
            )
        return (depth, "depth") if depth else (clouds, "cloud")

    def _read_frames(self, topics: list[str]) -> tuple[dict[str, list[Frame]], dict[str, Any]]:
        frames: dict[str, list[Frame]] = {t: [] for t in topics}
        firsts: dict[str, Any] = {}
        shape: dict[str, tuple] = {}
        conns = [c for t in topics for c in self.connections[t]]
        dups: Counter = Counter()
        for conn, bag_ns, raw in self._messages(conns, "the frames"):
            m = self._deserialize(raw, conn.msgtype, conn.topic)
            fid = frame_name(m.header.frame_id)
            key = (fid, int(m.height), int(m.width)) if self.kind == "depth" else (fid,)
            if conn.topic not in firsts:
                firsts[conn.topic], shape[conn.topic] = m, key
                if self.kind == "depth":
                    depth_from_image(m, conn.topic)
            elif key != shape[conn.topic]:
                what = "frame and image size" if self.kind == "depth" else "frame"
                raise SelfModelError(
                    f"topic {conn.topic} changes its {what} from {shape[conn.topic]} to {key}: one topic must be one fixed camera"
                )
            d = dups[(conn.id, bag_ns)]
            dups[(conn.id, bag_ns)] += 1
            frames[conn.topic].append(Frame(conn.topic, conn.id, int(bag_ns), d, self._stamp(m, bag_ns)))
        for t in topics:
            if not frames[t]:
                raise SelfModelError(f"topic {t} holds no messages")
        return frames, firsts

    def _static_transforms(self) -> StaticTransforms:
        tf = StaticTransforms()
        names = [t for t, ty in self.topic_types.items() if ty == TF_MESSAGE and t.rstrip("/").endswith("tf_static")]
        conns = [c for t in names for c in self.connections[t]]
        for conn, _, raw in self._messages(conns, "/tf_static"):
            m = self._deserialize(raw, conn.msgtype, conn.topic)
            for ts in m.transforms:
                where = f"/tf_static {frame_name(ts.header.frame_id)} -> {frame_name(ts.child_frame_id)}"
                tf.add(ts.header.frame_id, ts.child_frame_id, transform_matrix(ts.transform, where))
        return tf

    def _sources(self, topics: list[str], firsts: dict[str, Any], by_type: dict[str, list[str]]) -> dict[str, FrameSource]:
        if self.config.rig is not None:
            rig = RigConfig.from_json(self.config.rig)
            if len(rig.cameras) != len(topics):
                raise SelfModelError(
                    f"the rig {self.config.rig} has {len(rig.cameras)} camera(s) but {len(topics)} frame topic(s) are used "
                    f"({', '.join(topics)}): its cameras are the topics in order; choose them with --topics"
                )
            poses = {t: c.T_world_camera() for t, c in zip(topics, rig.cameras)}
            self.extrinsics = {"rig": str(Path(self.config.rig).resolve())}
        else:
            tf = self._static_transforms()
            poses = {}
            for t in topics:
                fid = frame_name(firsts[t].header.frame_id)
                T = tf.lookup(self.world_frame, fid)
                if T is None:
                    frames = ", ".join(tf.frames) or "none"
                    raise SelfModelError(
                        f"no /tf_static chain joins {t}'s frame {fid!r} to the world frame {self.world_frame!r} "
                        f"(static frames: {frames}): name the robot's base frame with --world-frame, or give the "
                        f"camera poses with --rig"
                    )
                poses[t] = T
            self.extrinsics = "tf_static"
        sources = {}
        for t in topics:
            fid = frame_name(firsts[t].header.frame_id)
            T = poses[t]
            if self.kind == "cloud":
                rec = {"topic": t, "frame_id": fid, "T_world_frame": T.tolist(),
                       "in_world_frame": self.config.rig is None and fid == self.world_frame}
                sources[t] = FrameSource(t, "cloud", fid, T, None, rec)
                continue
            info = self._camera_info(t, fid, by_type)
            K = np.asarray(_get(info, "k", "K"), dtype=np.float64).reshape(-1)
            D = np.asarray(_get(info, "d", "D"), dtype=np.float64).reshape(-1)
            img = firsts[t]
            if len(K) != 9 or not np.all(np.isfinite(K)):
                raise SelfModelError(f"the CameraInfo of {t} has no valid K matrix: {K.tolist()}")
            if np.any(np.abs(D) > 1e-9):
                raise SelfModelError(
                    f"the CameraInfo of {t} has distortion coefficients {D.tolist()} ({info.distortion_model}): "
                    f"record the rectified depth images (e.g. image_rect_raw), whose distortion is zero"
                )
            if int(getattr(info, "binning_x", 0)) > 1 or int(getattr(info, "binning_y", 0)) > 1:
                raise SelfModelError(f"the CameraInfo of {t} uses binning; record unbinned depth images")
            if (int(info.width), int(info.height)) != (int(img.width), int(img.height)):
                raise SelfModelError(
                    f"the CameraInfo of {t} is {info.width} x {info.height} but its images are {img.width} x {img.height}"
                )
            entry = {
                "name": t, "width": int(img.width), "height": int(img.height), "fx": float(K[0]), "fy": float(K[4]),
                # ROS/OpenCV: pixel (u, v) samples image point (u, v) of K; selfmodel's cameras
                # measure cx, cy from the image corner with pixel centres at u + 0.5
                "cx": float(K[2]) + 0.5, "cy": float(K[5]) + 0.5, "T_world_camera": T.tolist(),
            }
            if self.config.rig is not None:
                rc = rig.cameras[topics.index(t)]
                entry.update(near_m=rc.near_m, far_m=rc.far_m)
            cam = parse_camera(entry, f"camera {t}")
            rec = {**cam.record, "frame_id": fid, "encoding": str(img.encoding),
                   "camera_info_cx_cy": [float(K[2]), float(K[5])]}
            sources[t] = FrameSource(t, "depth", fid, cam.T_world_camera, cam, rec)
        return sources

    def _camera_info(self, topic: str, fid: str, by_type: dict[str, list[str]]) -> Any:
        infos = by_type.get(CAMERA_INFO, [])
        sibling = topic.rsplit("/", 1)[0] + "/camera_info"
        candidates = [sibling] if sibling in infos else []
        candidates += [t for t in infos if t != sibling]
        for t in candidates:
            first = self._first_message(t)
            if first is None:
                continue
            if t == sibling or frame_name(first[1].header.frame_id) == fid:
                return first[1]
        raise SelfModelError(
            f"no sensor_msgs/CameraInfo for the depth topic {topic} (looked for {sibling} and for any CameraInfo in "
            f"frame {fid!r}): record the camera_info topic with the images"
        )

    # ----- the table ----------------------------------------------------------------------
    def _fit_table(self, rng: np.random.Generator) -> None:
        cfg = self.config.table
        self.table: TablePlane | None = None
        self.table_searched = cfg.enabled
        if not cfg.enabled:
            return
        n = len(self.poses)
        picks = np.unique(np.linspace(0, n - 1, min(n, cfg.pool_poses)).round().astype(int))
        clouds = {}
        for i in picks:
            pose = self.poses[int(i)]
            clouds[int(i)] = np.concatenate([self._world_points(t, m)[0] for t, m in self._read_pose(pose, stream=False).items()])
        pooled = np.concatenate([pool_points(P, self.bounds_m, cfg) for P in clouds.values()])
        self.table = fit_table(pooled, self.bounds_m, cfg, rng)
        if self.table is not None:
            for i, P in clouds.items():
                check_body(self.table, P, self.bounds_m, cfg, self.poses[i].label)

    # ----- reading frames -----------------------------------------------------------------
    def _new_stream(self):
        conns = [c for t in self.frame_topics for c in self.connections[t]]
        self._stream_dups: Counter = Counter()
        return iter(self._messages(conns, "the frames"))

    def _read_pose(self, pose: BagPose, stream: bool = True) -> dict[str, Any]:
        """The decoded frame messages of a pose, by topic."""
        want = {(f.conn_id, f.bag_ns, f.dup): t for t, f in pose.frames.items()}
        raw: dict[str, bytes] = {}
        if not stream:
            for key, t in want.items():
                conn = next(c for c in self.connections[t] if c.id == key[0])
                hits = [r for _, _, r in self._messages_between(conn, key[1])]
                if key[2] >= len(hits):
                    raise SelfModelError(f"{pose.label}: a frame of {t} vanished from the bag")
                raw[t] = hits[key[2]]
        else:
            for key, t in want.items():
                if key in self._buffer:
                    raw[t] = self._buffer.pop(key)
            restarted = self._stream is None
            if self._stream is None:
                self._stream = self._new_stream()
            while len(raw) < len(want):
                try:
                    conn, bag_ns, data = next(self._stream)
                except StopIteration:
                    if restarted:
                        raise SelfModelError(f"{pose.label}: a frame vanished from the bag") from None
                    self._stream, restarted = self._new_stream(), True
                    continue
                d = self._stream_dups[(conn.id, bag_ns)]
                self._stream_dups[(conn.id, bag_ns)] += 1
                key = (conn.id, int(bag_ns), d)
                if key in want:
                    raw.setdefault(want[key], data)
                elif key in self._needed:
                    self._buffer[key] = data
            self._needed.difference_update(want)
        return {t: self._deserialize(raw[t], self.topic_types[t], t) for t in pose.frames}

    def _messages_between(self, conn, bag_ns: int):
        try:
            yield from self.reader.messages(connections=[conn], start=bag_ns, stop=bag_ns + 1)
        except Exception as e:
            raise SelfModelError(f"cannot read {conn.topic} from the bag {self.src}: {e}") from None

    def _world_points(self, topic: str, msg: Any) -> tuple[np.ndarray, Any]:
        """World points of one frame and what fusion needs of it: for depth, the image
        (metres) and a (h, w) mask of the pixels that have a point; for clouds, normals."""
        src = self.sources[topic]
        if src.kind == "depth":
            cam = src.camera.camera
            depth = depth_from_image(msg, topic)
            valid = np.isfinite(depth) & (depth > cam.near_m) & (depth < cam.far_m)
            p_cam = backproject(np.where(valid, depth, 0.0), cam, PIXEL_CENTER_OFFSET)[valid]
            T = src.T_world_frame
            return p_cam @ T[:3, :3].T + T[:3, 3], (depth, valid)
        P, N = points_from_cloud(msg, topic)
        T = src.T_world_frame
        return P @ T[:3, :3].T + T[:3, 3], (None if N is None else N @ T[:3, :3].T)

    # ----- the Recording protocol ---------------------------------------------------------
    def _table_drops(self, points: list[np.ndarray], bounds_m) -> list[np.ndarray]:
        """Per frame, (N_k,) True for its points that go with the table: on or below the
        plane, or a straggler of its depth noise among the points left inside the bounds."""
        table, cfg = self.table, self.config.table
        if table is None:
            return [np.zeros(len(P), dtype=bool) for P in points]
        lo, hi = np.asarray(bounds_m[0], float), np.asarray(bounds_m[1], float)
        gone = [table.removes(P, cfg.distance_m) for P in points]
        left = [np.flatnonzero(~g & np.all((P >= lo) & (P <= hi), axis=1)) for P, g in zip(points, gone)]
        strays = stragglers(table, np.concatenate([P[k] for P, k in zip(points, left)]), cfg)
        start = 0
        for g, k in zip(gone, left):
            g[k[strays[start : start + len(k)]]] = True
            start += len(k)
        return gone

    def observe(self, pose: BagPose, bounds_m, fusion: FusionConfig, rng: np.random.Generator):
        msgs = self._read_pose(pose)
        world = {t: self._world_points(t, m) for t, m in msgs.items()}
        if self.table is not None:
            check_body(self.table, np.concatenate([P for P, _ in world.values()]), bounds_m, self.config.table)
        drops = dict(zip(world, self._table_drops([P for P, _ in world.values()], bounds_m)))
        if self.kind == "depth":
            views = []
            for t, (_, (depth, valid)) in world.items():
                gone = np.zeros_like(valid)
                gone[valid] = drops[t]
                cam = self.sources[t].camera
                views.append(DepthView(np.where(gone, 0.0, depth), cam.camera, cam.T_world_camera,
                                       pixel_offset=PIXEL_CENTER_OFFSET))
            P, N, nv, C = fuse_depth_views(views, *bounds_m, replace(fusion, normals="cloud"), rng, return_camera=True)
            rig_index = np.array([list(self.sources).index(t) for t in world], dtype=np.uint8)
            return P, N, nv, rig_index[C]  # which rig camera saw each point (self-calibration)
        return self._fuse_clouds(world, drops, bounds_m, fusion, rng)

    def _fuse_clouds(self, world: dict, drops: dict, bounds_m, fusion: FusionConfig, rng: np.random.Generator):
        lo, hi = np.asarray(bounds_m[0], float), np.asarray(bounds_m[1], float)
        pts, nrm, eye = [], [], []
        for t, (P, N) in world.items():
            keep = np.all((P >= lo) & (P <= hi), axis=1) & ~drops[t]
            pts.append(P[keep])
            nrm.append(None if N is None else N[keep])
            vp = self.sources[t].viewpoint_m
            eye.append(None if vp is None else np.broadcast_to(vp, (int(keep.sum()), 3)))
        P = np.concatenate(pts)
        if len(P) == 0:
            raise SelfModelError("no point of the clouds lies inside the scene bounds (after the table's removal)")
        known_eye = all(e is not None for e in eye)
        if all(n is not None for n in nrm):
            N = np.concatenate(nrm)
            if known_eye:  # face the camera that saw each point
                E = np.concatenate(eye)
                N = np.where((np.sum(N * (E - P), axis=1) < 0)[:, None], -N, N)
            return fuse_clouds(P, N, lo, hi, fusion, rng)
        if not known_eye:  # a cloud in the world frame: no viewpoint, orient by rays
            P_out, N_out, nv = fuse_clouds(P, None, lo, hi, fusion, rng)
            return P_out, orient_outward(P_out, N_out), nv
        # normals by PCA over the fused cloud, facing the camera that saw each point, as
        # depth images get them; thinned to the fusion's voxels first
        E = np.concatenate(eye)
        sel = voxel_pick(P, fusion.voxel_m, rng)
        P, E = P[sel], E[sel]
        return fuse_clouds(P, cloud_normals(P, E, fusion.cloud_normal_k), lo, hi, fusion, rng)

    def rig_record(self, fusion: FusionConfig) -> dict:
        if self.kind == "depth":
            cams = tuple(s.camera.camera for s in self.sources.values())
            return RigConfig(cameras=cams, fusion=replace(fusion, normals="cloud")).to_dict()
        return {"fusion": asdict(fusion)}

    def provenance(self) -> dict:
        return {
            "bag": self.bag_kind,
            "kind": self.kind,
            "topics": list(self.frame_topics),
            "joint_topics": list(self.joint_topics),
            "world_frame": self.world_frame,
            "extrinsics": self.extrinsics,
            "cameras": [s.record for s in self.sources.values()],
            "sync_tolerance_s": self.config.sync_tolerance_s,
            "min_joint_change_rad": self.config.min_joint_change_rad,
            "max_joint_speed_rad_s": self.config.max_joint_speed_rad_s,
            "poses_dropped_moving": self.poses_moving,
            "frames": self.frames_total,
            "frames_skipped_no_joint_reading": self.frames_skipped,
            "frames_skipped_per_topic": self.skipped_per_topic,
            "poses": len(self.poses),
            "poses_dropped_unmoved": self.poses_unmoved,
            "cameras_per_pose": {str(k): v for k, v in self.cameras_per_pose.items()},
            "joint_readings": int(len(self.reading_ns)),
            "joint_messages_without_all_joints": self.joint_messages_partial,
            "joint_messages_with_nan": self.joint_messages_nan,
            "joint_names_ignored": self.joint_names_ignored,
            "stamps_from_bag_time": self.stamps_from_bag_time,
            "table": None if self.table is None else {**self.table.record(), "distance_m": self.config.table.distance_m},
            "table_searched": self.table_searched,
        }

    def close(self) -> None:
        if self._stream is not None:
            try:
                self._stream.close()
            except Exception:
                pass
            self._stream = None
        if getattr(self, "reader", None) is not None:
            try:
                self.reader.close()
            except Exception:
                pass
            self.reader = None


def report_lines(manifest: dict) -> list[str]:
    """What a bag's ingest did, for the user (from the dataset manifest's ``ingest`` entry)."""
    g = manifest["ingest"]
    tol = g["sync_tolerance_s"]
    lines = [
        f"rosbag         {g['frames']} frames on {len(g['topics'])} topic(s) ({g['kind']}) -> {g['poses']} poses; "
        f"cameras per pose {', '.join(f'{k}: {v}' for k, v in g['cameras_per_pose'].items())}",
        f"time sync      {g['frames_skipped_no_joint_reading']} frame(s) skipped: no joint reading within {tol:g} s"
        + (f"; {g['poses_dropped_moving']} pose(s) dropped: joints faster than {g['max_joint_speed_rad_s']:g} rad/s"
           if g["poses_dropped_moving"] else "")
        + (f"; {g['poses_dropped_unmoved']} pose(s) dropped: joints moved less than {g['min_joint_change_rad']:g} rad"
           if g["poses_dropped_unmoved"] else ""),
        f"extrinsics     {'/tf_static to ' + repr(g['world_frame']) if g['extrinsics'] == 'tf_static' else 'rig ' + g['extrinsics']['rig']}",
    ]
    if g["table"] is not None:
        t = g["table"]
        lines.append(
            f"table          removed: plane z = {t['height_at_origin_m']:.3f} m at the origin, tilted {t['tilt_deg']:.1f} deg "
            f"(points less than {t['distance_m']:g} m above it, and below it)"
        )
    else:
        lines.append("table          " + ("none found (no near-horizontal plane covers enough of the bounds)"
                                         if g["table_searched"] else "removal off"))
    if g["joint_names_ignored"]:
        lines.append(f"joints         ignored names the robot lacks: {', '.join(g['joint_names_ignored'])}")
    return lines


def ingest_rosbag(
    src: str | os.PathLike,
    out: str | os.PathLike,
    robot: Robot,
    config: RosbagConfig | None = None,
    *,
    points_per_pose: int | None = None,
    bounds_m=None,
    seed: int = 0,
    overwrite: bool = False,
    shard_size: int = 100,
    progress: bool = True,
) -> Dataset:
    """Ingest a ROS 1 or ROS 2 bag as a dataset at ``out`` (see the module docstring); the
    staging and publishing are :func:`~selfmodel.data.ingest_job.ingest_recording`'s, so a
    failure leaves an existing dataset as it was. What was skipped or removed is stored
    under the manifest's ``ingest`` entry (:func:`report_lines` words it)."""
    config = config or RosbagConfig()
    out = Path(out)
    if shard_size < 1:
        raise SelfModelError(f"shard size must be at least 1; got {shard_size}")
    if points_per_pose is not None and points_per_pose < 1:
        raise SelfModelError(f"--points must be at least 1; got {points_per_pose}")
    if out.is_dir() and (out / MANIFEST).exists() and not overwrite:  # before reading a long bag
        read_manifest(out)
        raise SelfModelError(f"a dataset already exists at {out}; use --overwrite to replace it")
    bounds = scene_bounds(robot, bounds_m)
    recording = RosbagRecording(src, robot, config, bounds, seed)
    try:
        return ingest_recording(recording, "rosbag", str(Path(src).resolve()), out, robot,
                                points_per_pose=points_per_pose, bounds=bounds, seed=seed, overwrite=overwrite,
                                shard_size=shard_size, progress=progress)
    finally:
        recording.close()


__all__ = [
    "BagPose",
    "Frame",
    "RosbagConfig",
    "RosbagRecording",
    "StaticTransforms",
    "depth_from_image",
    "ingest_rosbag",
    "match_frames",
    "points_from_cloud",
    "report_lines",
    "transform_matrix",
]
