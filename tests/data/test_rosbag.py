"""`selfmodel ingest --format rosbag`: bags written with `rosbags` from simulated observations of a
tiny robot (depth images + CameraInfo + /tf_static + JointState, or PointCloud2), ROS 2 (sqlite3
and mcap) and ROS 1, with a table under the robot; ingested back, they give the simulator's
dataset within 1 mm. Every bad input is refused with one line, nothing written."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from conftest import BOX_ARM_URDF, small_rig
from selfmodel.cli import main
from selfmodel.collect import Simulator
from selfmodel.collect.fusion import angle_deg, fuse_depth_views
from selfmodel.collect.rig import TINYRENDERER_PIXEL_OFFSET, backproject
from selfmodel.collect.simulator import pose_rng
from selfmodel.data import Dataset
from selfmodel.data.ingest import ingest_dataset
from selfmodel.data.rosbag import Frame, RosbagConfig, StaticTransforms, ingest_rosbag, match_frames
from selfmodel.errors import SelfModelError
from selfmodel.robots import RobotSpec, load_robot


T0_NS = 1_700_000_000 * 10**9
POSE_PERIOD_NS = 500_000_000  # one pose every 0.5 s
BOUNDS = ((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84))
#: optical frame (z forward, x right, y down) in its camera link (x forward, z up), REP 103
T_LINK_OPTICAL = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])

T_ROBOT_URDF = """<?xml version="1.0"?>
<robot name="t_robot">
  <link name="base"><visual><origin xyz="0 0 0.15"/><geometry><box size="0.06 0.06 0.3"/></geometry></visual>
    <collision><origin xyz="0 0 0.15"/><geometry><box size="0.06 0.06 0.3"/></geometry></collision></link>
  <joint name="turn" type="revolute"><parent link="base"/><child link="plate"/><origin xyz="0 0 0.3"/>
    <axis xyz="0 0 1"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <link name="plate"><visual><origin xyz="0 0 0.005"/><geometry><box size="0.4 0.4 0.01"/></geometry></visual>
    <collision><origin xyz="0 0 0.005"/><geometry><box size="0.4 0.4 0.01"/></geometry></collision></link>
</robot>
"""


def tiny_robot(tmp_path_factory, name: str, urdf: str):
    d = tmp_path_factory.mktemp(name)
    (d / f"{name}.urdf").write_text(urdf)
    spec = RobotSpec(name=name, urdf_path=str(d / f"{name}.urdf"), active_joints=("turn",), ee_link="base",
                     bounds_m=BOUNDS)
    return load_robot(spec)


def simulator(robot) -> Simulator:
    rig = small_rig(points=16384)
    return Simulator(robot, replace(rig, fusion=replace(rig.fusion, voxel_m=0.002)), robot.scene_bounds(), seed=0)


def add_box(robot, half_m, centre_m) -> int:
    """A box seen by the cameras (visual only) in the robot's PyBullet world."""
    pb, cid = robot._pb, robot.client_id
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half_m), physicsClientId=cid)
    return pb.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, basePosition=list(centre_m), physicsClientId=cid)


def render_scene(robot, q_rad, table: bool):
    """Depth views of every pose; with a table (top at z = 0) and a box outside the bounds."""
    sim = simulator(robot)
    extra = []
    if table:
        extra = [add_box(robot, (0.6, 0.6, 0.01), (0.0, 0.0, -0.01)), add_box(robot, (0.05, 0.2, 0.1), (0.7, 0.0, 0.1))]
    try:
        return sim, [sim.render(q) for q in q_rad]
    finally:
        for b in extra:
            robot._pb.removeBody(b, physicsClientId=robot.client_id)


# ----------------------------------------------------------------------------------------
# writing bags with rosbags
# ----------------------------------------------------------------------------------------
class Bag:
    """A ROS 1 ('ros1') or ROS 2 ('sqlite3', 'mcap') bag being written."""

    def __init__(self, path: Path, kind: str):
        self.kind = kind
        self.ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
        if kind == "ros1":  # the ROS 1 store of rosbags lacks tf2_msgs
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
            self.w = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer2(path, version=9, storage_plugin=plugin)
        self.w.open()
        self.conns = {}
        self.T = self.ts.types

    def header(self, t_ns: int, frame: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        extra = {"seq": 0} if self.kind == "ros1" else {}
        return self.T["std_msgs/msg/Header"](**extra, stamp=stamp, frame_id=frame)

    def write(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.kind == "ros1" else self.ts.serialize_cdr(msg, msgtype)
        self.w.write(self.conns[topic], t_ns, data)

    def close(self) -> None:
        self.w.close()

    # ----- messages ---------------------------------------------------------------------
    def joint_state(self, t_ns: int, names, positions) -> None:
        m = self.T["sensor_msgs/msg/JointState"](header=self.header(t_ns, ""), name=list(names),
                                                 position=np.asarray(positions, np.float64),
                                                 velocity=np.zeros(0), effort=np.zeros(0))
        self.write("/joint_states", "sensor_msgs/msg/JointState", m, t_ns)

    def tf_static(self, t_ns: int, edges) -> None:
        T = self.T
        out = []
        for parent, child, M in edges:
            x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
            tf = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                                                  rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
            out.append(T["geometry_msgs/msg/TransformStamped"](header=self.header(t_ns, parent), child_frame_id=child,
                                                               transform=tf))
        self.write("/tf_static", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=out), t_ns)

    def camera_info(self, topic: str, t_ns: int, frame: str, cam) -> None:
        # TinyRenderer's pixel (u, v) samples image point (u, v + 1) of a camera whose principal
        # point is the image centre: in ROS's convention (pixel (u, v) at K's (u, v)) that is
        # cx = width / 2, cy = height / 2 - 1
        cx, cy = cam.principal_point
        K = [cam.fx, 0.0, cx - TINYRENDERER_PIXEL_OFFSET[0], 0.0, cam.fy, cy - TINYRENDERER_PIXEL_OFFSET[1], 0.0, 0.0, 1.0]
        names = ("D", "K", "R", "P") if self.kind == "ros1" else ("d", "k", "r", "p")
        fields = dict(zip(names, (np.zeros(5), np.array(K), np.eye(3).reshape(-1), np.zeros(12))))
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        m = self.T["sensor_msgs/msg/CameraInfo"](header=self.header(t_ns, frame), height=cam.height, width=cam.width,
                                                 distortion_model="plumb_bob", **fields, binning_x=0, binning_y=0, roi=roi)
        self.write(topic, "sensor_msgs/msg/CameraInfo", m, t_ns)

    def depth(self, topic: str, t_ns: int, frame: str, depth_m: np.ndarray, encoding: str) -> None:
        if encoding == "16UC1":
            a = np.round(depth_m / 0.001).astype("<u2")
        elif encoding == "32FC1":
            a = depth_m.astype("<f4")
        else:  # a colour image: three bytes a pixel
            a = np.zeros(depth_m.shape + (3,), np.uint8)
        h, w = depth_m.shape
        m = self.T["sensor_msgs/msg/Image"](header=self.header(t_ns, frame), height=h, width=w, encoding=encoding,
                                            is_bigendian=0, step=a.nbytes // h, data=np.frombuffer(a.tobytes(), np.uint8))
        self.write(topic, "sensor_msgs/msg/Image", m, t_ns)

    def cloud(self, topic: str, t_ns: int, frame: str, points: np.ndarray) -> None:
        """An organized cloud (NaN where a pixel saw nothing), x y z float32 and 4 bytes of padding."""
        h, w, _ = points.shape
        rec = np.zeros((h, w, 4), "<f4")
        rec[..., :3] = points
        PF = self.T["sensor_msgs/msg/PointField"]
        fields = [PF(name=c, offset=4 * k, datatype=7, count=1) for k, c in enumerate("xyz")]
        m = self.T["sensor_msgs/msg/PointCloud2"](header=self.header(t_ns, frame), height=h, width=w, fields=fields,
                                                  is_bigendian=False, point_step=16, row_step=16 * w,
                                                  data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=False)
        self.write(topic, "sensor_msgs/msg/PointCloud2", m, t_ns)


def camera_edges(sim: Simulator, world: str = "base"):
    edges = []
    for k, T_world_opt in enumerate(sim.T_nominal):
        T_world_link = T_world_opt @ np.linalg.inv(T_LINK_OPTICAL)
        edges.append((world, f"cam{k}_link", T_world_link))
        edges.append((f"cam{k}_link", f"cam{k}_depth_optical_frame", T_LINK_OPTICAL))
    return edges


def write_bag(path: Path, kind: str, sim: Simulator, q_rad, views, *, mode: str = "depth", joints=True,
              joint_names=None, frame_offset_ns: int = 1_000_000, extra_frames: int = 2, colour: bool = True,
              tf: bool = True) -> Path:
    """A recording of the poses: joint states at each pose's time (plus a reading 30 ms later with
    other angles, as while moving), each camera's frame 0-4 ms after it (``frame_offset_ns`` per
    camera), and ``extra_frames`` frames of camera 0 with no joint reading near them."""
    bag = Bag(path, kind)
    robot = sim.robot
    names = joint_names or ["gripper", *robot.joint_names]
    encodings = ["32FC1", "32FC1", "32FC1", "16UC1", "16UC1"]
    if tf:
        bag.tf_static(T0_NS - 10**9, camera_edges(sim))
    for k, cam in enumerate(sim.rig.cameras):
        if mode == "depth":
            bag.camera_info(f"/cam{k}/depth/camera_info", T0_NS - 10**9, f"cam{k}_depth_optical_frame", cam)
    last = T0_NS
    for i, (q, vs) in enumerate(zip(q_rad, views)):
        t = T0_NS + i * POSE_PERIOD_NS
        last = t
        if joints:
            bag.joint_state(t, names, [0.01, *q] if joint_names is None else q)
            bag.joint_state(t + 30_000_000, names, [0.01, *(q + 0.2)] if joint_names is None else q + 0.2)
        for k, v in enumerate(vs):
            tk = t + k * frame_offset_ns
            frame = f"cam{k}_depth_optical_frame"
            if mode == "depth":
                bag.depth(f"/cam{k}/depth/image_rect_raw", tk, frame, v.depth_m, encodings[k])
                if colour and k == 0:
                    bag.depth("/cam0/color/image_raw", tk, f"cam{k}_color_optical_frame", v.depth_m, "rgb8")
            else:
                bag.cloud(f"/cam{k}/depth/points", tk, frame, optical_cloud(v))
    for e in range(extra_frames):
        t = last + (e + 1) * 200_000_000
        v = views[-1][0]
        if mode == "depth":
            bag.depth("/cam0/depth/image_rect_raw", t, "cam0_depth_optical_frame", v.depth_m, encodings[0])
        else:
            bag.cloud("/cam0/depth/points", t, "cam0_depth_optical_frame", optical_cloud(v))
    bag.close()
    return path


def optical_cloud(view) -> np.ndarray:
    """The camera-frame (optical axes) points of a simulated depth view, (h, w, 3), NaN where missing."""
    valid = view.depth_m > 0
    p = backproject(np.where(valid, view.depth_m, 0.0), view.camera, view.pixel_offset)
    p[~valid] = np.nan
    return p


# ----------------------------------------------------------------------------------------
# fixtures
# ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def box_arm(tmp_path_factory):
    r = tiny_robot(tmp_path_factory, "box_arm", BOX_ARM_URDF)
    yield r
    r.close()


@pytest.fixture(scope="module")
def poses(box_arm):
    return box_arm.sample_valid(4, np.random.default_rng(3), box_arm.scene_bounds())


@pytest.fixture(scope="module")
def table_scene(box_arm, poses):
    return render_scene(box_arm, poses, table=True)


@pytest.fixture(scope="module")
def clear_scene(box_arm, poses):
    return render_scene(box_arm, poses, table=False)


@pytest.fixture(scope="module")
def table_bag(table_scene, poses, tmp_path_factory) -> Path:
    sim, views = table_scene
    return write_bag(tmp_path_factory.mktemp("bags") / "table", "sqlite3", sim, poses, views)


def run_cli(args, capsys):
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def assert_refused(capsys, args, *needles):
    rc, out, err = run_cli(args, capsys)
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("selfmodel: error: "), err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def on_surface_m(robot, q, points_m) -> np.ndarray:
    mesh = robot.posed_mesh(q)
    _, d, _ = trimesh.proximity.closest_point(mesh, points_m)
    return d


# ----------------------------------------------------------------------------------------
# round trips
# ----------------------------------------------------------------------------------------
def test_ros2_depth_bag_with_a_table_round_trips_within_1mm(box_arm, poses, table_bag, clear_scene, tmp_path, capsys):
    out = tmp_path / "out"
    rc, text, err = run_cli(["ingest", "--format", "rosbag", "--src", str(table_bag), "--out", str(out),
                             "--robot", box_arm.spec.urdf_path, "--joints", "turn", "--ee-link", "base",
                             "--bounds", *map(str, [*BOUNDS[0], *BOUNDS[1]]), "--quiet"], capsys)
    assert rc == 0, err
    assert "2 frame(s) skipped: no joint reading within 0.01 s" in text
    assert "ignored names the robot lacks: gripper" in text
    ds = Dataset(out)
    g = ds.manifest["ingest"]
    assert len(ds) == len(poses) and g["poses"] == len(poses) and g["frames"] == 5 * len(poses) + 2
    assert g["frames_skipped_no_joint_reading"] == 2 and g["cameras_per_pose"] == {"5": len(poses)}
    assert g["topics"] == [f"/cam{k}/depth/image_rect_raw" for k in range(5)]  # not the colour image
    assert abs(g["table"]["height_at_origin_m"]) < 0.002 and g["table"]["tilt_deg"] < 0.5
    sim, clear_views = clear_scene
    for i, q in enumerate(poses):
        pose = ds[i]
        np.testing.assert_array_equal(pose.joints_rad, q)
        d = on_surface_m(box_arm, q, pose.points_m)
        assert d.max() < 1e-3, f"pose {i}: a point {d.max() * 1e3:.2f} mm off the robot (table or background left)"
        assert pose.points_m[:, 2].min() > 0.0099  # the table and the lowest centimetre went together
        # the simulator's own cloud of the same pose without a table, above the removed slab,
        # is covered by the ingested one
        ref = fuse_depth_views(clear_views[i], *box_arm.scene_bounds(), sim.rig.fusion, pose_rng(0, i))[0]
        ref = ref[ref[:, 2] > 0.012]
        gap, _ = cKDTree(pose.points_m).query(ref)
        assert np.median(gap) < 1e-4 and np.percentile(gap, 95) < 1e-3, f"pose {i}: {np.percentile(gap, 95) * 1e3:.2f} mm"


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_table_free_bag_gives_the_simulators_dataset(kind, box_arm, poses, clear_scene, tmp_path):
    """ROS 1 and ROS 2 mcap: with no table, the ingested clouds are the simulator's fused clouds."""
    sim, views = clear_scene
    src = write_bag(tmp_path / ("bag.bag" if kind == "ros1" else "bag"), kind, sim, poses, views)
    cfg = RosbagConfig(table=replace(RosbagConfig().table, enabled=False))
    if kind == "ros1":
        ds = ingest_rosbag(src, tmp_path / "out", box_arm, cfg, progress=False)
    else:  # the same through the generic entry point
        ds = ingest_dataset("rosbag", src, tmp_path / "out", box_arm, rosbag=cfg, progress=False)
    assert ds.manifest["ingest"]["bag"] == ("ros1" if kind == "ros1" else "ros2")
    assert ds.manifest["ingest"]["table"] is None
    for i, q in enumerate(poses):
        pose = ds[i]
        np.testing.assert_array_equal(pose.joints_rad, q)
        ref, _, _, ref_cam = fuse_depth_views(views[i], *box_arm.scene_bounds(), sim.rig.fusion, pose_rng(0, i),
                                              return_camera=True)
        d, j = cKDTree(ref).query(pose.points_m)
        # every point remembers the rig camera that saw it (the cameras' self-calibration needs it)
        assert ds.has_camera_ids and np.mean(ds.gather("camera", [i])[0] == ref_cam[j]) > 0.95
        # float32 depth is exact to micrometres, 16UC1 to its millimetre steps (<= 0.63 mm along a ray)
        assert np.median(d) < 1e-4 and np.percentile(d, 99) < 1e-3, f"pose {i}: p99 {np.percentile(d, 99) * 1e3:.3f} mm"
        assert np.mean(d > 1e-3) < 0.005  # where a millimetre step moves a pixel's point into another voxel
        assert on_surface_m(box_arm, q, pose.points_m).max() < 1e-3


def test_pointcloud2_bag_round_trips_with_outward_normals(box_arm, poses, table_scene, tmp_path):
    sim, views = table_scene
    src = write_bag(tmp_path / "clouds", "mcap", sim, poses, views, mode="cloud")
    ds = ingest_rosbag(src, tmp_path / "out", box_arm, RosbagConfig(), points_per_pose=4096, progress=False)
    g = ds.manifest["ingest"]
    assert g["kind"] == "cloud" and g["frames_skipped_no_joint_reading"] == 2 and g["table"] is not None
    for i, q in enumerate(poses):
        pose = ds[i]
        np.testing.assert_array_equal(pose.joints_rad, q)
        mesh = box_arm.posed_mesh(q)
        _, d, face = trimesh.proximity.closest_point(mesh, pose.points_m)
        assert d.max() < 1e-3
        outward = angle_deg(pose.normals, mesh.face_normals[face])
        assert np.median(outward) < 20 and np.mean(outward > 90) < 0.05


def test_noisy_clouds_leave_no_table_stragglers(box_arm, poses, table_scene, tmp_path):
    """Depth noise like a D435's (sigma 2 mm at 1 m, growing with the square of the distance) lifts
    table points out of the removed slab (hundreds a pose at this resolution); none is left."""
    sim, views = table_scene
    rng = np.random.default_rng(5)
    noisy = [[replace(v, depth_m=np.where(v.depth_m > 0, v.depth_m + rng.normal(0, 1, v.depth_m.shape) * 0.002
                                           * v.depth_m**2, 0.0)) for v in vs] for vs in views]
    src = write_bag(tmp_path / "bag", "sqlite3", sim, poses, noisy, mode="cloud")
    ds = ingest_rosbag(src, tmp_path / "out", box_arm, RosbagConfig(), progress=False)
    assert ds.manifest["ingest"]["table"]["tilt_deg"] < 0.5
    for i, q in enumerate(poses):
        d = on_surface_m(box_arm, q, ds[i].points_m)
        assert np.median(d) < 3e-3 and d.max() < 0.025, f"pose {i}: a point {d.max() * 1e3:.0f} mm off the robot"


def test_rig_file_replaces_tf_static(box_arm, poses, clear_scene, tmp_path):
    sim, views = clear_scene
    src = write_bag(tmp_path / "bag", "sqlite3", sim, poses[:2], views[:2], tf=False)
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(sim.rig.to_dict()))
    with pytest.raises(SelfModelError, match="no /tf_static chain joins"):
        ingest_rosbag(src, tmp_path / "a", box_arm, RosbagConfig(), progress=False)
    cfg = RosbagConfig(rig=str(rig), table=replace(RosbagConfig().table, enabled=False))
    ds = ingest_rosbag(src, tmp_path / "b", box_arm, cfg, progress=False)
    assert "rig" in ds.manifest["ingest"]["extrinsics"]
    assert on_surface_m(box_arm, poses[0], ds[0].points_m).max() < 1e-3


# ----------------------------------------------------------------------------------------
# time sync
# ----------------------------------------------------------------------------------------
def frames_at(topic, times_ms):
    return [Frame(topic, 1, int(t * 1e6), 0, int(t * 1e6)) for t in times_ms]


def test_frames_within_the_tolerance_of_one_reading_fuse_into_one_pose():
    readings = np.array([0, 10, 20, 500, 510], dtype=np.int64) * 1_000_000
    frames = {"a": frames_at("a", [1, 502, 900]), "b": frames_at("b", [14, 507])}
    poses, skipped = match_frames(readings, frames, 10_000_000)
    # a at 1 ms and b at 14 ms share the reading at 10 ms (0 ms would leave b out); a at 502 ms and
    # b at 507 ms fit both 500 and 510, and 500 is nearer in total (2 + 7 ms against 8 + 3 ms)
    assert [(r, sorted(m)) for r, m in poses] == [(1, ["a", "b"]), (3, ["a", "b"])]
    assert [f.stamp_ns for f in skipped] == [900_000_000]  # never matched to a farther reading


def test_static_transforms_chain_both_ways():
    tf = StaticTransforms()
    A = np.eye(4)
    A[:3, 3] = (1, 0, 0)
    B = np.eye(4)
    B[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    tf.add("/world", "base", A)
    tf.add("world", "cam", B)
    np.testing.assert_allclose(tf.lookup("base", "cam"), np.linalg.inv(A) @ B, atol=1e-12)
    assert tf.lookup("base", "elsewhere") is None


# ----------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------
def cli_args(src, out, robot, *extra):
    return ["ingest", "--format", "rosbag", "--src", str(src), "--out", str(out), "--robot", robot.spec.urdf_path,
            "--joints", "turn", "--ee-link", "base", "--quiet", *extra]


def test_a_bag_without_joint_states_is_refused(box_arm, poses, clear_scene, tmp_path, capsys):
    sim, views = clear_scene
    src = write_bag(tmp_path / "bag", "sqlite3", sim, poses[:1], views[:1], joints=False)
    assert_refused(capsys, cli_args(src, tmp_path / "out", box_arm), "has no joint states")
    assert not (tmp_path / "out").exists()


def test_a_bag_without_depth_or_clouds_is_refused(box_arm, poses, tmp_path, capsys):
    bag = Bag(tmp_path / "bag", "sqlite3")
    bag.joint_state(T0_NS, ["turn"], [0.1])
    bag.depth("/cam0/color/image_raw", T0_NS, "cam0_color_optical_frame", np.zeros((4, 6)), "rgb8")
    bag.close()
    assert_refused(capsys, cli_args(tmp_path / "bag", tmp_path / "out", box_arm), "no depth images", "no sensor_msgs/PointCloud2")
    assert not (tmp_path / "out").exists()


def test_joint_names_the_robot_lacks_are_refused_naming_the_missing_ones(box_arm, poses, clear_scene, tmp_path, capsys):
    sim, views = clear_scene
    src = write_bag(tmp_path / "bag", "sqlite3", sim, poses[:1], views[:1], joint_names=["j1"])
    line = assert_refused(capsys, cli_args(src, tmp_path / "out", box_arm), "lack the robot's joint(s) turn", "they name j1")
    assert "box_arm has turn" in line


def test_frames_with_no_joint_reading_within_the_tolerance(box_arm, poses, clear_scene, tmp_path, capsys):
    """Frames 0-4 ms after their reading: a 2 ms tolerance keeps cameras 0-2 of each pose, skips and
    counts the rest; when every frame is too far, the bag is refused with the typical offset."""
    sim, views = clear_scene
    src = write_bag(tmp_path / "bag", "sqlite3", sim, poses[:2], views[:2], extra_frames=1)
    cfg = RosbagConfig(sync_tolerance_s=0.002, table=replace(RosbagConfig().table, enabled=False))
    ds = ingest_rosbag(src, tmp_path / "out", box_arm, cfg, progress=False)
    g = ds.manifest["ingest"]
    assert g["poses"] == 2 and g["cameras_per_pose"] == {"3": 2}
    assert g["frames_skipped_no_joint_reading"] == 2 * 2 + 1
    assert g["frames_skipped_per_topic"] == {"/cam3/depth/image_rect_raw": 2, "/cam4/depth/image_rect_raw": 2,
                                              "/cam0/depth/image_rect_raw": 1}
    with pytest.raises(SelfModelError, match="no frame in .* has a joint reading within .* median distance .* 0.050 s"):
        _ingest_shifted(tmp_path, sim, poses, views, box_arm)


def test_stop_and_go_keeps_one_still_pose_per_stop(box_arm, poses, clear_scene, tmp_path):
    """Joint states at 100 Hz and frames at 30 Hz all along: 0.3 s stops at three poses joined by
    0.2 s moves. Frames taken while moving are dropped, and one pose is kept per stop."""
    sim, views = clear_scene
    bag = Bag(tmp_path / "bag", "sqlite3")
    bag.tf_static(T0_NS - 10**9, camera_edges(sim))
    for k, cam in enumerate(sim.rig.cameras):
        bag.camera_info(f"/cam{k}/depth/camera_info", T0_NS - 10**9, f"cam{k}_depth_optical_frame", cam)
    stops = poses[:3]
    timeline = []  # (t_ns, q, index of the stop whose view the cameras see, or None while moving)
    t = T0_NS
    for s_i, q in enumerate(stops):
        if s_i:
            for k in range(1, 21):  # the move, arriving at the last step
                timeline.append((t, stops[s_i - 1] + (q - stops[s_i - 1]) * k / 20, None))
                t += 10_000_000
        for _ in range(30):
            timeline.append((t, q, s_i))
            t += 10_000_000
    frame_every = 33_333_333
    next_frame, n_frames = T0_NS, 0
    for t_r, q, s_i in timeline:
        bag.joint_state(t_r, ["turn"], q)
        if t_r >= next_frame:
            n_frames += 1
            vs = views[s_i if s_i is not None else 0]
            for k, v in enumerate(vs):
                bag.depth(f"/cam{k}/depth/image_rect_raw", t_r + 2_000_000, f"cam{k}_depth_optical_frame", v.depth_m, "32FC1")
            next_frame += frame_every
    bag.close()
    cfg = RosbagConfig(max_joint_speed_rad_s=0.02, min_joint_change_rad=0.01,
                       table=replace(RosbagConfig().table, enabled=False))
    ds = ingest_rosbag(tmp_path / "bag", tmp_path / "out", box_arm, cfg, progress=False)
    g = ds.manifest["ingest"]
    assert len(ds) == 3 and g["poses_dropped_moving"] >= 6 and g["poses_dropped_unmoved"] >= 20
    for i, q in enumerate(stops):
        np.testing.assert_array_equal(ds[i].joints_rad, q)
        assert on_surface_m(box_arm, q, ds[i].points_m).max() < 1e-3
    assert g["poses"] + g["poses_dropped_moving"] + g["poses_dropped_unmoved"] == n_frames  # every frame matched
    moving = Bag(tmp_path / "moving", "sqlite3")  # frames only while the arm moves: nothing is left
    moving.tf_static(T0_NS - 10**9, camera_edges(sim))
    moving.camera_info("/cam0/depth/camera_info", T0_NS - 10**9, "cam0_depth_optical_frame", sim.rig.cameras[0])
    for k in range(10):
        moving.joint_state(T0_NS + k * 10_000_000, ["turn"], poses[0] + 0.01 * k)
        moving.depth("/cam0/depth/image_rect_raw", T0_NS + k * 10_000_000, "cam0_depth_optical_frame",
                     views[0][0].depth_m, "32FC1")
    moving.close()
    with pytest.raises(SelfModelError, match="no pose of .* is left: 10 of 10 were moving faster than"):
        ingest_rosbag(tmp_path / "moving", tmp_path / "none", box_arm, cfg, progress=False)
    assert not (tmp_path / "none").exists()


def _ingest_shifted(tmp_path, sim, poses, views, robot):
    bag = Bag(tmp_path / "shifted", "sqlite3")
    bag.tf_static(T0_NS - 10**9, camera_edges(sim))
    for k, cam in enumerate(sim.rig.cameras):
        bag.camera_info(f"/cam{k}/depth/camera_info", T0_NS - 10**9, f"cam{k}_depth_optical_frame", cam)
    bag.joint_state(T0_NS, ["turn"], poses[0])
    for k, v in enumerate(views[0]):
        bag.depth(f"/cam{k}/depth/image_rect_raw", T0_NS + 50_000_000, f"cam{k}_depth_optical_frame", v.depth_m, "32FC1")
    bag.close()
    return ingest_rosbag(tmp_path / "shifted", tmp_path / "o3", robot, RosbagConfig(), progress=False)


def test_a_plane_fit_that_would_remove_most_of_the_body_is_refused(tmp_path_factory, tmp_path, capsys):
    """A robot whose top is a wide plate and no table: the plane found is the plate, and nearly
    everything else lies below it."""
    robot = tiny_robot(tmp_path_factory, "t_robot", T_ROBOT_URDF)
    try:
        q = robot.sample_valid(3, np.random.default_rng(0), robot.scene_bounds())
        sim, views = render_scene(robot, q, table=False)
        src = write_bag(tmp_path / "bag", "sqlite3", sim, q, views)
        line = assert_refused(capsys, cli_args(src, tmp_path / "out", robot), "would remove most of the body",
                              "lie below it", "--table none")
        assert "z = 0.31" in line
        assert not (tmp_path / "out").exists()
        rc, _, err = run_cli(cli_args(src, tmp_path / "out", robot, "--table", "none"), capsys)
        assert rc == 0, err
    finally:
        robot.close()


def test_an_existing_dataset_is_kept_and_rosbag_options_need_the_rosbag_format(box_arm, table_bag, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    assert_refused(capsys, cli_args(table_bag, out / "x", box_arm, "--sync-tolerance-s", "-1"), "--sync-tolerance-s")
    assert_refused(capsys, ["ingest", "--format", "cloud", "--src", str(tmp_path), "--out", str(out / "y"),
                            "--sync-tolerance-s", "0.02"], "--sync-tolerance-s applies to --format rosbag only")
    assert_refused(capsys, cli_args(tmp_path / "nothing.bag", out / "z", box_arm), "bag not found")
    assert_refused(capsys, cli_args(tmp_path, out / "z", box_arm), "not a ROS 2 bag")
    assert not any((out / n).exists() for n in ("x", "y", "z"))
    with pytest.raises(SelfModelError, match="rosbag settings apply to --format rosbag only"):
        ingest_dataset("cloud", tmp_path, out / "w", box_arm, rosbag=RosbagConfig())

