"""Small datasets of the wx200, intact and damaged (tiny rig), shared by the damage tests
(import the fixtures into a test module; a conftest.py here would shadow the top-level one)."""

from dataclasses import replace

import pytest

from selfmodel.collect.rig import RigConfig
from selfmodel.robots.damage import Damage
from selfmodel.data.collect_job import collect_dataset
from selfmodel.robots import load_robot


def small_rig(width: int = 160, height: int = 120, points: int = 1024) -> RigConfig:
    """The paper's five cameras at a tiny resolution (as the top-level conftest's)."""
    rig = RigConfig()
    cams = tuple(replace(c, width=width, height=height) for c in rig.cameras)
    return replace(rig, cameras=cams, fusion=replace(rig.fusion, points_per_pose=points, voxel_m=0.004))


@pytest.fixture(scope="session")
def dmg_data(tmp_path_factory):
    """Datasets by name: 'intact' (10 poses), 'stuck_elbow' (elbow at 90 deg), 'stuck_wrist'
    (wrist_angle at -45 deg), 'stick' (15 cm on the end effector), 4 poses each, seed 0;
    'intact_more' (4 poses, seed 7), 'stuck_elbow30' (elbow at 30 deg, 2 poses)."""
    root = tmp_path_factory.mktemp("dmg")
    robot = load_robot("wx200")
    rig = small_rig(points=1024)
    cases = {"intact": (None, 10), "stuck_elbow": ("stuck:elbow:90", 4), "stuck_wrist": ("stuck:wrist_angle:-45", 4),
             "stick": ("stick:0.15:0.01", 4), "intact_more": (None, 4), "stuck_elbow30": ("stuck:elbow:30", 2)}
    out = {}
    for name, (d, n) in cases.items():
        seed = 7 if name == "intact_more" else 0
        out[name] = collect_dataset(root / name, robot, n, rig=rig, seed=seed, shard_size=5, progress=False,
                                    damage=None if d is None else Damage.parse(d)).path
    robot.close()
    return out


@pytest.fixture(scope="session")
def oracle_wx200():
    from selfmodel.query import OracleSelfModel

    robot = load_robot("wx200")
    yield OracleSelfModel(robot)
    robot.close()


@pytest.fixture(autouse=False)
def one_thread():
    """torch on one thread (the CI machine has two cores, shared by two test workers)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
