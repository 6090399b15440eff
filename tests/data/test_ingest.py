"""`selfmodel ingest`: round trips of the three source formats, and every bad input refused
with one line (no traceback, nothing on disk lost)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from selfmodel.cli import main
from selfmodel.collect import RigConfig, Simulator
from selfmodel.collect.fusion import angle_deg
from selfmodel.data import Dataset, write_ply
from selfmodel.data.ingest import ingest_dataset, orient_outward
from selfmodel.errors import SelfModelError
from selfmodel.robots import load_robot

DEPTH_SCALE_M = 0.0001  # 16-bit PNG depth in units of 0.1 mm
PIXEL_CENTRE_SHIFT = (0.5, -0.5)  # TinyRenderer pixel (u, v) = a pixel-centre camera with (cx + 0.5, cy - 0.5)


@pytest.fixture(scope="module")
def robot():
    r = load_robot("wx200")
    yield r
    r.close()


def small_sim(robot, width: int, height: int, points: int) -> Simulator:
    rig = RigConfig()
    rig = replace(
        rig,
        cameras=tuple(replace(c, width=width, height=height) for c in rig.cameras),
        fusion=replace(rig.fusion, points_per_pose=points),
    )
    return Simulator(robot, rig, robot.scene_bounds(), seed=0)


def sample_joints(robot, n: int, seed: int = 1) -> np.ndarray:
    return robot.sample_valid(n, np.random.default_rng(seed), robot.scene_bounds())


# ----------------------------------------------------------------------------------------
# source writers
# ----------------------------------------------------------------------------------------
def write_depth_source(root: Path, sim: Simulator, q_rad: np.ndarray, png_poses: set[int] = frozenset()) -> Path:
    """Render each pose with the simulator and write it as a depth recording."""
    root.mkdir(parents=True)
    cameras = []
    for k, (cam, T) in enumerate(zip(sim.rig.cameras, sim.T_nominal)):
        cx, cy = cam.principal_point
        cameras.append({
            "name": f"cam{k}", "width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy,
            "cx": cx + PIXEL_CENTRE_SHIFT[0], "cy": cy + PIXEL_CENTRE_SHIFT[1], "T_world_camera": T.tolist(),
        })
    poses = []
    for i, q in enumerate(q_rad):
        files = {}
        for k, view in enumerate(sim.render(q)):
            if i in png_poses:
                name = f"pose{i:04d}_cam{k}.png"
                Image.fromarray(np.round(view.depth_m / DEPTH_SCALE_M).astype(np.uint16)).save(root / name)
            else:
                name = f"pose{i:04d}_cam{k}.npy"
                np.save(root / name, view.depth_m.astype(np.float32))
            files[f"cam{k}"] = name
        poses.append({"joints_rad": q.tolist(), "depth": files})
    (root / "manifest.json").write_text(json.dumps({"depth_scale": DEPTH_SCALE_M, "cameras": cameras, "poses": poses}))
    return root


def write_cloud_source(root: Path, observations, kinds: list[str]) -> Path:
    """One cloud per observation: 'ply' (with normals), 'ply-bare' (without), or 'npz' (without)."""
    root.mkdir(parents=True)
    poses = []
    for i, (o, kind) in enumerate(zip(observations, kinds)):
        if kind == "npz":
            name = f"p{i}.npz"
            np.savez(root / name, points=o.points_m)
        else:
            name = f"p{i}.ply"
            write_ply(root / name, o.points_m, o.normals if kind == "ply" else None)
        poses.append({"cloud": name, "joints_rad": o.q_rad.tolist(), "ee_m": o.ee_m.tolist()})
    (root / "manifest.json").write_text(json.dumps({"poses": poses}))
    return root


def write_official_source(root: Path, robot, q_rad: np.ndarray, clouds: dict[int, np.ndarray] | None = None) -> Path:
    """The paper's layout: mesh_{i}.ply and robot_state.json ([position, velocity] x 5, EE).
    Pose i is the true posed mesh, or the cloud ``clouds[i]`` (N, 3) without normals."""
    root.mkdir(parents=True)
    state = {}
    for i, q in enumerate(q_rad):
        if clouds and i in clouds:
            write_ply(root / f"mesh_{i}.ply", clouds[i])
        else:
            robot.posed_mesh(q).export(root / f"mesh_{i}.ply")
        state[str(i)] = [[float(v), 0.0] for v in q] + [[0.0, 0.0]] + [robot.ee_position(q).tolist()]
    (root / "robot_state.json").write_text(json.dumps(state))
    return root


@pytest.fixture(scope="module")
def observations(robot):
    sim = small_sim(robot, 320, 240, 4096)
    return [sim.sample_and_observe(i) for i in range(3)]


@pytest.fixture(scope="module")
def depth_source(robot, tmp_path_factory) -> Path:
    sim = small_sim(robot, 160, 120, 1024)
    return write_depth_source(tmp_path_factory.mktemp("depth") / "src", sim, sample_joints(robot, 3), png_poses={1})


@pytest.fixture(scope="module")
def cloud_source(observations, tmp_path_factory) -> Path:
    return write_cloud_source(tmp_path_factory.mktemp("cloud") / "src", observations, ["ply", "ply-bare", "npz"])


@pytest.fixture
def depth_copy(depth_source, tmp_path) -> Path:
    return Path(shutil.copytree(depth_source, tmp_path / "src"))


@pytest.fixture
def cloud_copy(cloud_source, tmp_path) -> Path:
    return Path(shutil.copytree(cloud_source, tmp_path / "src"))


# ----------------------------------------------------------------------------------------
# round trips
# ----------------------------------------------------------------------------------------
def test_depth_round_trip_lies_on_the_true_surface(robot, depth_source, tmp_path):
    ds = ingest_dataset("depth", depth_source, tmp_path / "out", robot, points_per_pose=1024, progress=False)
    manifest = json.loads((depth_source / "manifest.json").read_text())
    assert len(ds) == 3 and ds.points_per_pose == 1024
    assert ds.manifest["source"] == "ingest:depth"
    assert [c["name"] for c in ds.manifest["ingest"]["cameras"]] == [f"cam{k}" for k in range(5)]
    assert not ds.has_link_transforms
    for i in range(3):
        pose = ds[i]
        q = np.asarray(manifest["poses"][i]["joints_rad"])
        np.testing.assert_array_equal(pose.joints_rad, q)
        assert np.all(np.isnan(pose.ee_m)) and pose.T_world_link is None
        mesh = robot.posed_mesh(q)
        closest, dist_m, face = trimesh.proximity.closest_point(mesh, pose.points_m)
        assert np.median(dist_m) < 1e-3, f"pose {i} (png: {i == 1}): median {np.median(dist_m) * 1e3:.2f} mm"
        outward = angle_deg(pose.normals, mesh.face_normals[face])
        assert np.median(outward) < 30 and np.mean(outward > 90) < 0.05
    assert ds.gather("n_voxels", np.arange(3)).min() > 500


def test_depth_matches_the_simulators_own_fusion(robot, depth_source, tmp_path):
    """The ingested points are (nearly) those the simulator itself fuses from the same images."""
    sim = small_sim(robot, 160, 120, 1024)
    ds = ingest_dataset("depth", depth_source, tmp_path / "out", robot, points_per_pose=1024, progress=False)
    o = sim.observe(ds[0].joints_rad, np.random.default_rng(0))
    dist_m, _ = cKDTree(o.points_m).query(ds[0].points_m)
    assert np.median(dist_m) < 1e-4


def test_cloud_round_trip_via_the_cli(observations, cloud_source, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["ingest", "--format", "cloud", "--src", str(cloud_source), "--out", str(out), "--points", "2048", "--quiet"]
    rc = main(args)
    assert rc == 0, capsys.readouterr().err
    assert "ingest:cloud" in capsys.readouterr().out
    ds = Dataset(out)
    assert len(ds) == 3 and ds.manifest["source"] == "ingest:cloud" and sum(len(v) for v in ds.split.values()) == 3
    for i, o in enumerate(observations):
        pose = ds[i]
        np.testing.assert_array_equal(pose.joints_rad, o.q_rad)
        np.testing.assert_allclose(pose.ee_m, o.ee_m)
        dist_m, nearest = cKDTree(o.points_m).query(pose.points_m)
        assert dist_m.max() < 2e-5  # every stored point is a source point (quantized on disk)
        angle = angle_deg(pose.normals / np.linalg.norm(pose.normals, axis=1, keepdims=True), o.normals[nearest])
        if i == 0:  # normals given: kept
            assert np.max(angle) < 1.0
        else:  # normals estimated: pointing out of the body
            assert np.median(angle) < 20, f"pose {i}: median {np.median(angle):.1f} deg"
            assert np.mean(angle > 90) < 0.05


def test_cloud_from_csv_reorders_named_joint_columns(robot, observations, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    order = [2, 0, 3, 1]
    names = [robot.joint_names[j] for j in order]
    lines = ["cloud," + ",".join(names) + ",ee_x,ee_y,ee_z"]
    for i, o in enumerate(observations[:2]):
        np.savez(src / f"c{i}.npz", points=o.points_m, normals=o.normals)
        values = [float(o.q_rad[j]) for j in order] + [float(v) for v in o.ee_m]
        lines.append(f"c{i}.npz," + ",".join(map(repr, values)))
    (src / "manifest.csv").write_text("\n".join(lines) + "\n")
    ds = ingest_dataset("cloud", src, tmp_path / "out", robot, points_per_pose=512, progress=False)
    np.testing.assert_array_equal(ds.joints_rad, np.stack([o.q_rad for o in observations[:2]]))
    np.testing.assert_allclose(ds[1].ee_m, observations[1].ee_m)


def test_official_round_trip(robot, observations, tmp_path):
    q_rad = np.concatenate([sample_joints(robot, 2, seed=5), observations[0].q_rad[None]])
    src = write_official_source(tmp_path / "src", robot, q_rad, clouds={2: observations[0].points_m})
    ds = ingest_dataset("official", src, tmp_path / "out", robot, points_per_pose=1024, progress=False)
    assert ds.manifest["source"] == "ingest:official" and len(ds) == 3
    np.testing.assert_allclose(ds.joints_rad, q_rad)
    for i, q in enumerate(q_rad):
        pose = ds[i]
        np.testing.assert_allclose(pose.ee_m, robot.ee_position(q))
        mesh = robot.posed_mesh(q)
        _, dist_m, face = trimesh.proximity.closest_point(mesh, pose.points_m)
        assert np.median(dist_m) < 1e-4
        angle = angle_deg(pose.normals, mesh.face_normals[face])
        if i < 2:  # a mesh: sampled on the faces, face normals
            assert np.median(angle) < 1.0
        else:  # an observed cloud without normals: estimated and oriented outward
            assert np.median(angle) < 20 and np.mean(angle > 90) < 0.05
    again = ingest_dataset("official", src, tmp_path / "again", robot, points_per_pose=1024, progress=False)
    np.testing.assert_array_equal(again.gather("points_m", [0, 1]), ds.gather("points_m", [0, 1]))


def test_official_ignores_extra_joint_states_and_reads_index_order(robot, tmp_path):
    q_rad = sample_joints(robot, 2, seed=6)
    src = write_official_source(tmp_path / "src", robot, q_rad)
    (src / "mesh_1.ply").rename(src / "mesh_10.ply")
    state = json.loads((src / "robot_state.json").read_text())
    (src / "robot_state.json").write_text(json.dumps({"10": state["1"], "0": state["0"]}))
    ds = ingest_dataset("official", src, tmp_path / "out", robot, points_per_pose=256, progress=False)
    np.testing.assert_allclose(ds.joints_rad, q_rad)


def test_bounds_clip_and_shards_of_100(robot, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    rng = np.random.default_rng(0)
    p_m = rng.uniform(-0.1, 0.1, (400, 3)) + (0.0, 0.0, 0.3)
    np.savez(src / "c.npz", points=p_m, normals=np.tile((0.0, 0.0, 1.0), (400, 1)))
    poses = [{"cloud": "c.npz", "joints_rad": [0.0, 0.0, 0.0, 0.0]} for _ in range(205)]
    (src / "manifest.json").write_text(json.dumps({"poses": poses}))
    bounds_m = (-1, -1, 0.3, 1, 1, 1)
    ds = ingest_dataset("cloud", src, tmp_path / "out", robot, points_per_pose=64, bounds_m=bounds_m, progress=False)
    assert sorted(p.name for p in (tmp_path / "out" / "shards").iterdir()) == [
        "poses_0000000_0000100", "poses_0000100_0000200", "poses_0000200_0000205"
    ]
    assert ds.gather("points_m", np.arange(205))[..., 2].min() >= 0.3
    assert ds.bounds_m[0].tolist() == [-1, -1, 0.3]
    assert not any(p.name.startswith(".") for p in (tmp_path / "out").iterdir())


def test_overwrite_replaces_a_dataset(robot, cloud_source, tmp_path):
    out = tmp_path / "out"
    ingest_dataset("cloud", cloud_source, out, robot, points_per_pose=128, progress=False)
    (out / "notes.txt").write_text("mine")
    ds = ingest_dataset("cloud", cloud_source, out, robot, points_per_pose=256, overwrite=True, progress=False)
    assert ds.points_per_pose == 256 and (out / "notes.txt").read_text() == "mine"


def test_orient_outward_fixes_flipped_normals_of_a_box():
    box = trimesh.creation.box(extents=(0.1, 0.04, 0.3))
    p_m, face = trimesh.sample.sample_surface(box, 3000, seed=0)
    true = box.face_normals[face]
    signs = np.where(np.random.default_rng(0).random(len(p_m)) < 0.5, -1.0, 1.0)
    fixed = orient_outward(p_m, true * signs[:, None])
    assert np.mean(np.sum(fixed * true, axis=1) > 0) > 0.99


# ----------------------------------------------------------------------------------------
# bad input: one line, non-zero exit, no traceback, nothing lost
# ----------------------------------------------------------------------------------------
def cli_error(capsys, fmt: str, src: Path, out: Path, *extra: str) -> str:
    rc = main(["ingest", "--format", fmt, "--src", str(src), "--out", str(out), "--points", "256", "--quiet", *extra])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc != 0
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("selfmodel: error: "), err
    return lines[0]


def edit_json(path: Path, change) -> None:
    d = json.loads(path.read_text())
    change(d)
    path.write_text(json.dumps(d))


def test_missing_source_folder(capsys, tmp_path):
    assert "source folder not found" in cli_error(capsys, "depth", tmp_path / "nowhere", tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "fmt, needs", [("depth", "manifest.json"), ("cloud", "manifest.json or manifest.csv"), ("official", "robot_state.json")]
)
def test_missing_manifest(capsys, tmp_path, fmt, needs):
    (tmp_path / "src").mkdir()
    assert needs in cli_error(capsys, fmt, tmp_path / "src", tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "text, says", [("{not json", "malformed JSON"), ("[1, 2]", "JSON object"), ('{"cameras": []}', "poses")]
)
def test_malformed_depth_manifest(capsys, depth_copy, tmp_path, text, says):
    (depth_copy / "manifest.json").write_text(text)
    assert says in cli_error(capsys, "depth", depth_copy, tmp_path / "out")


@pytest.mark.parametrize(
    "state, says",
    [
        ("{oops", "malformed JSON"),
        ('{"zero": [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0, 0]]}', "not a pose index"),
        ('{"0": [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]]}', "end-effector position must hold 3 numbers"),
        ('{"0": [[0, 0], [0, 0], [0, 0], [0, 0, 0]]}', "3 joint states; wx200 has 4 active joints"),
        ('{"0": [["a", 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0, 0]]}', "joint state 0 must be [position, velocity]"),
    ],
)
def test_malformed_robot_state(capsys, robot, tmp_path, state, says):
    src = write_official_source(tmp_path / "src", robot, sample_joints(robot, 1))
    (src / "robot_state.json").write_text(state)
    assert says in cli_error(capsys, "official", src, tmp_path / "out")


def test_official_missing_mesh(capsys, robot, tmp_path):
    src = write_official_source(tmp_path / "src", robot, sample_joints(robot, 2))
    (src / "mesh_1.ply").unlink()
    assert "mesh_1.ply" in cli_error(capsys, "official", src, tmp_path / "out")


def test_wrong_number_of_joints(capsys, cloud_copy, tmp_path):
    edit_json(cloud_copy / "manifest.json", lambda d: d["poses"][1].update(joints_rad=[0.1, 0.2, 0.3]))
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")
    assert "pose 1" in line and "4 active joints" in line and "got 3" in line


def test_nan_joints_json(capsys, depth_copy, tmp_path):
    text = (depth_copy / "manifest.json").read_text()
    d = json.loads(text)
    d["poses"][2]["joints_rad"][0] = float("nan")
    (depth_copy / "manifest.json").write_text(json.dumps(d))  # json writes NaN, as numpy users do
    line = cli_error(capsys, "depth", depth_copy, tmp_path / "out")
    assert "pose 2" in line and "NaN or infinity" in line


def test_infinite_joints_csv(capsys, cloud_copy, tmp_path):
    (cloud_copy / "manifest.json").unlink()
    (cloud_copy / "manifest.csv").write_text("cloud,j1,j2,j3,j4\np0.ply,0,0,0,0\np1.ply,0,inf,0,0\n")
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")
    assert "pose 1" in line and "NaN or infinity" in line


def test_non_numeric_csv(capsys, cloud_copy, tmp_path):
    (cloud_copy / "manifest.json").unlink()
    (cloud_copy / "manifest.csv").write_text("cloud,j1,j2,j3,j4\np0.ply,0,zero,0,0\n")
    assert "line 2" in cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")


def test_missing_depth_image(capsys, depth_copy, tmp_path):
    (depth_copy / "pose0002_cam3.npy").unlink()
    line = cli_error(capsys, "depth", depth_copy, tmp_path / "out")
    assert "pose 2" in line and "pose0002_cam3.npy" in line and "not found" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["pose0002_cam3.npy", "pose0001_cam0.png"])
def test_truncated_depth_image(capsys, depth_copy, tmp_path, name):
    data = (depth_copy / name).read_bytes()
    (depth_copy / name).write_bytes(data[: len(data) // 3])
    line = cli_error(capsys, "depth", depth_copy, tmp_path / "out")
    assert "unreadable or truncated" in line and name in line
    assert not (tmp_path / "out").exists()


def test_depth_png_must_be_16_bit(capsys, depth_copy, tmp_path):
    Image.fromarray(np.zeros((120, 160), np.uint8)).save(depth_copy / "pose0001_cam0.png")
    assert "16-bit" in cli_error(capsys, "depth", depth_copy, tmp_path / "out")


def test_depth_image_size_differs_from_its_camera(capsys, depth_copy, tmp_path):
    np.save(depth_copy / "pose0000_cam1.npy", np.ones((240, 320), np.float32))
    line = cli_error(capsys, "depth", depth_copy, tmp_path / "out")
    assert "320 x 240" in line and "cam1 is 160 x 120" in line


def test_fx_differs_from_fy(capsys, depth_copy, tmp_path):
    edit_json(depth_copy / "manifest.json", lambda d: d["cameras"][4].update(fy=d["cameras"][4]["fx"] * 1.02))
    line = cli_error(capsys, "depth", depth_copy, tmp_path / "out")
    assert "cam4" in line and "square pixels" in line


def test_unknown_camera_and_bad_extrinsics(capsys, depth_copy, tmp_path):
    edit_json(depth_copy / "manifest.json", lambda d: d["poses"][0]["depth"].update(cam9="x.npy"))
    assert "unknown camera 'cam9'" in cli_error(capsys, "depth", depth_copy, tmp_path / "out")
    def scaled_extrinsics(d: dict) -> None:
        d["poses"][0]["depth"].pop("cam9")
        d["cameras"][0]["T_world_camera"] = np.diag([2.0, 1, 1, 1]).tolist()

    edit_json(depth_copy / "manifest.json", scaled_extrinsics)
    assert "not a rigid transform" in cli_error(capsys, "depth", depth_copy, tmp_path / "out")


def test_missing_cloud_file(capsys, cloud_copy, tmp_path):
    (cloud_copy / "p2.npz").unlink()
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")
    assert "pose 2" in line and "p2.npz" in line and "not found" in line


@pytest.mark.parametrize("name", ["p0.ply", "p2.npz"])
def test_truncated_cloud_file(capsys, cloud_copy, tmp_path, name):
    data = (cloud_copy / name).read_bytes()
    (cloud_copy / name).write_bytes(data[: len(data) // 2])
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")
    assert "unreadable or truncated" in line and name in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "arrays, says",
    [
        ({"points": np.zeros((0, 3))}, "holds no points"),
        ({"points": np.full((50, 3), np.nan)}, "empty or all NaN"),
        ({"normals": np.zeros((50, 3))}, "lacks the array 'points'"),
        ({"points": np.zeros((50, 2))}, "(N, 3)"),
    ],
)
def test_empty_or_malformed_npz_cloud(capsys, cloud_copy, tmp_path, arrays, says):
    np.savez(cloud_copy / "p2.npz", **arrays)
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")
    assert says in line and "pose 2" in line


def test_empty_ply_cloud(capsys, cloud_copy, tmp_path):
    write_ply(cloud_copy / "p1.ply", np.zeros((0, 3)))
    assert "holds no points" in cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")


def test_cloud_outside_the_bounds(capsys, cloud_copy, tmp_path):
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out", "--bounds", "5", "5", "5", "6", "6", "6")
    assert "pose 0" in line


def test_bad_bounds_and_points(capsys, cloud_copy, tmp_path):
    bad_bounds = ["--bounds", "0", "0", "0", "1", "-1", "1"]
    assert "min < max" in cli_error(capsys, "cloud", cloud_copy, tmp_path / "out", *bad_bounds)
    assert "at least 1" in cli_error(capsys, "cloud", cloud_copy, tmp_path / "out", "--points", "0")


def test_output_folder_not_empty(capsys, cloud_copy, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert "not empty" in cli_error(capsys, "cloud", cloud_copy, out)
    assert "not a selfmodel dataset" in cli_error(capsys, "cloud", cloud_copy, out, "--overwrite")
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "precious"


def test_existing_dataset_refused_and_kept_when_overwrite_fails(robot, capsys, cloud_copy, tmp_path):
    out = tmp_path / "out"
    ingest_dataset("cloud", cloud_copy, out, robot, points_per_pose=128, progress=False)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    line = cli_error(capsys, "cloud", cloud_copy, out)
    assert "already exists" in line and "--overwrite" in line and "--resume" not in line
    np.savez(cloud_copy / "p2.npz", points=np.full((50, 3), np.nan))  # fails at the last pose
    assert "all NaN" in cli_error(capsys, "cloud", cloud_copy, out, "--overwrite")
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert len(Dataset(out)) == 3


def test_the_entry_keeps_the_public_names_and_every_source_shares_one_pipeline():
    """data/ingest.py is the thin entry over the modules split by job: its public names are
    those modules' objects, and files, bags and arrays all go through ingest_job."""
    from selfmodel.data import arrays, ingest, ingest_cloud, ingest_depth, ingest_job, normals, rosbag

    assert ingest.read_cloud is ingest_cloud.read_cloud and ingest.DepthRecording is ingest_depth.DepthRecording
    assert ingest.orient_outward is normals.orient_outward is rosbag.orient_outward is arrays.orient_outward
    assert ingest.ingest_recording is ingest_job.ingest_recording is rosbag.ingest_recording is arrays.ingest_recording
    assert all(hasattr(ingest, name) for name in ingest.__all__)


def test_api_raises_selfmodel_error(robot, tmp_path):
    with pytest.raises(SelfModelError, match="unknown ingest format"):
        ingest_dataset("video", tmp_path, tmp_path / "out", robot)


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_manifest_files_outside_the_source_are_refused(capsys, cloud_copy, tmp_path, monkeypatch, how):
    from selfmodel.data import ingest_cloud

    outside = tmp_path / "other"
    outside.mkdir()
    shutil.copy(cloud_copy / "p1.ply", outside / "p1.ply")
    name = {"absolute": str(outside / "p1.ply"), "dotdot": "../other/p1.ply", "symlink": "link.ply"}[how]
    if how == "symlink":
        (cloud_copy / "link.ply").symlink_to(outside / "p1.ply")
    edit_json(cloud_copy / "manifest.json", lambda d: d["poses"][1].update(cloud=name))
    read = []
    monkeypatch.setattr(ingest_cloud, "read_cloud", lambda path: read.append(path) or pytest.fail("a cloud was read"))
    line = cli_error(capsys, "cloud", cloud_copy, tmp_path / "out")
    assert "pose 1" in line and ("absolute path" in line if how == "absolute" else "outside the source folder" in line)
    assert not read and not (tmp_path / "out").exists()
