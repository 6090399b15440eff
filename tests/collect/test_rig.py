import math

import numpy as np
import pybullet as pb
import pytest

from selfmodel.collect.fusion import DepthView, angle_deg, fuse_depth_views
from selfmodel.collect.rig import (
    TINYRENDERER_PIXEL_OFFSET,
    CameraConfig,
    FusionConfig,
    RigConfig,
    backproject,
    image_normals,
    paper_cameras,
    render_depth,
)
from selfmodel.errors import SelfModelError

HALF = 0.1  # cube half extent
CENTER = np.array([0.05, -0.03, 0.3])
YAW = 0.5


@pytest.fixture(scope="module")
def cube_client():
    cid = pb.connect(pb.DIRECT)
    vs = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[HALF] * 3, physicsClientId=cid)
    pb.createMultiBody(
        baseVisualShapeIndex=vs,
        basePosition=CENTER.tolist(),
        baseOrientation=pb.getQuaternionFromEuler([0, 0, YAW]),
        physicsClientId=cid,
    )
    yield cid
    pb.disconnect(cid)


def _cube_frame(p_world):
    c, s = math.cos(YAW), math.sin(YAW)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (p_world - CENTER) @ R, R


def test_paper_rig_geometry():
    cams = paper_cameras()
    assert len(cams) == 5
    c = cams[0]
    assert (c.width, c.height, c.hfov_deg) == (640, 480, 69.4)
    assert abs(c.fx - 320 / math.tan(math.radians(34.7))) < 1e-9
    # the camera's z axis points at its target
    T = c.T_world_camera()
    d = np.asarray(c.target_m) - np.asarray(c.position_m)
    np.testing.assert_allclose(T[:3, 2], d / np.linalg.norm(d))


@pytest.mark.parametrize("cam_index", [0, 2, 4])
def test_cube_points_lie_on_faces_with_outward_normals(cube_client, cam_index):
    cam = paper_cameras()[cam_index]
    T = cam.T_world_camera()
    depth = render_depth(pb, cube_client, cam, T)
    valid = depth > 0
    assert valid.sum() > 2000
    p_cam = backproject(depth, cam, TINYRENDERER_PIXEL_OFFSET)
    n_cam, ok = image_normals(p_cam, valid)
    p_world = p_cam[valid & ok] @ T[:3, :3].T + T[:3, 3]
    n_world = n_cam[valid & ok] @ T[:3, :3].T
    local, R = _cube_frame(p_world)
    # distance to the cube's surface: every point within a pixel footprint
    q = np.abs(local) - HALF
    sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    footprint = np.linalg.norm(p_world - T[:3, 3], axis=1) / cam.fx
    assert np.all(np.abs(sdf) <= footprint)
    assert np.median(np.abs(sdf)) < 1e-4
    # outward normal = the normal of the face the point lies on
    face = np.argmax(np.abs(local) / HALF, axis=1)
    n_true_local = np.zeros_like(local)
    n_true_local[np.arange(len(local)), face] = np.sign(local[np.arange(len(local)), face])
    n_true = n_true_local @ R.T
    ang = angle_deg(n_world, n_true)
    assert np.median(ang) < 1.0
    assert np.mean(ang < 10.0) > 0.97


def test_fused_cube_has_fixed_count_and_even_density(cube_client):
    rng = np.random.default_rng(0)
    views = [DepthView(render_depth(pb, cube_client, c, c.T_world_camera()), c, c.T_world_camera(), TINYRENDERER_PIXEL_OFFSET) for c in paper_cameras()]
    fusion = FusionConfig(points_per_pose=3000, voxel_m=0.005)
    P, N, nvox = fuse_depth_views(views, (-0.45, -0.45, 0), (0.45, 0.45, 0.84), fusion, rng)
    assert P.shape == (3000, 3) and N.shape == (3000, 3)
    assert nvox > 3000
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-6)
    # one point per 5 mm voxel: no two points closer than a voxel diagonal's worth of crowding
    from scipy.spatial import cKDTree

    d, _ = cKDTree(P).query(P, k=2)
    assert np.percentile(d[:, 1], 5) > 0.001
    # five views see five faces (top and four sides); all seen
    local, _ = _cube_frame(P)
    face = np.argmax(np.abs(local) / HALF, axis=1) * 2 + (local[np.arange(len(P)), np.argmax(np.abs(local) / HALF, axis=1)] > 0)
    assert len(np.unique(face)) == 5


def test_rig_config_round_trip_and_validation(tmp_path):
    rig = RigConfig()
    p = tmp_path / "rig.json"
    import json

    p.write_text(json.dumps(rig.to_dict()))
    assert RigConfig.from_json(p) == rig
    with pytest.raises(SelfModelError):
        RigConfig.from_dict({"cameras": [{"position_m": [0, 0, 1], "target_m": [0, 0, 1]}]})
    with pytest.raises(SelfModelError):
        RigConfig.from_dict({"cameras": [{"position_m": [0, 0, 1], "target_m": [0, 0, 0], "bogus": 1}]})
    p.write_text("{not json")
    with pytest.raises(SelfModelError, match="cannot read rig"):
        RigConfig.from_json(p)


def test_fitted_rig_scales_about_the_bounds():
    rig = RigConfig().fitted_to((-0.9, -0.9, 0.0), (0.9, 0.9, 1.68))
    np.testing.assert_allclose(rig.cameras[0].position_m, (2.0, 2.0, 0.84))
    np.testing.assert_allclose(rig.cameras[4].position_m, (0.0, 0.0, 3.0))


def test_custom_principal_point_backprojects_consistently():
    cam = CameraConfig(position_m=(1, 0, 0), target_m=(0, 0, 0), width=40, height=30, cx=18.0, cy=16.0)
    depth = np.full((30, 40), 2.0)
    p = backproject(depth, cam)
    # pixel whose centre is the principal point lies on the optical axis
    assert abs(p[15, 17, 0]) < 0.5 * 2.0 / cam.fx + 1e-9 and abs(p[15, 17, 1]) < 2.0 / cam.fx
