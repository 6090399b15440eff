"""Cheap stand-ins for the stages downstream of training on the tree robots (panda_hand: 7
revolute + 2 prismatic finger joints; a1: 12 revolute joints in four legs), shared by the tasks,
damage and viewer tests (import the fixtures into a test module; a conftest.py in a test folder
would shadow the top-level one; importable because pytest puts tests/ on sys.path).

* :func:`tree_robot`: the robot and its exact differentiable oracle on a coarse (2 cm) mesh grid
  (loaded once per session, its grids kept in pytest's cache folder: they take seconds to
  build even at 2 cm, a minute at the default spacing);
* :func:`true_tree_net`: a ``fast`` network whose kinematic tree is the URDF's TRUE tree
  (:func:`selfmodel.query.oracle.urdf_structure`) and whose parts are plain balls around the
  true links each joint moves (tiny part networks, residuals zero): the learned model with its
  kinematics exactly right, without training;
* :func:`tree_dataset` / :func:`true_tree_run`: a tiny simulated dataset and a run folder holding
  that network (run.json as the training loop writes it), for the stages that read a run.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from selfmodel.model.fast import FastConfig, FastSDFNet
from selfmodel.model.structure import KinematicStructure
from selfmodel.normalizer import Normalizer
from selfmodel.query.oracle import DifferentiableOracle, urdf_structure
from selfmodel.robots import load_robot

#: Node spacing of the oracles' mesh grids here, metres (coarse: the grids build in seconds).
GRID_M = 0.02


@pytest.fixture(autouse=True)
def one_thread():
    """Each test on one torch thread (import it into the test module: it applies to every test there)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def grid_cache(pytestconfig) -> Path:
    """Where the oracles' grids are kept: pytest's cache folder (built on the first run, then
    read; ``--cache-clear`` empties it; the grids are keyed by their mesh and settings)."""
    return Path(pytestconfig.cache.mkdir("tree_oracle_grids"))


_ROBOTS: dict[str, tuple] = {}


def tree_robot(name: str, cache: Path):
    """(robot, differentiable oracle) of a built-in robot, loaded once per session."""
    if name not in _ROBOTS:
        r = load_robot(name)
        _ROBOTS[name] = (r, DifferentiableOracle(r, mesh_grid_m=GRID_M, cache_dir=cache))
    return _ROBOTS[name]


def normalizer_of(robot) -> Normalizer:
    lo, hi = robot.scene_bounds()
    return Normalizer(tuple(map(float, lo)), tuple(map(float, hi)), tuple(map(float, robot.q_lower_rad)),
                      tuple(map(float, robot.q_upper_rad)))


def part_links(robot, structure: KinematicStructure) -> list[list[int]]:
    """The links of each part (part 0: the static base; part j + 1: the links joint j moves and
    none of the joints it carries), found by moving one joint at a time."""
    def depth(j: int) -> int:
        d = 0
        while j >= 0:
            j, d = structure.joints[j].parent, d + 1
        return d

    q0 = np.zeros(robot.dof)
    T0 = robot.link_transforms(q0)
    moved = np.zeros((robot.dof, robot.num_links), bool)
    for j in range(robot.dof):
        q = q0.copy()
        q[j] += 0.3 * (robot.q_upper_rad[j] - robot.q_lower_rad[j])
        moved[j] = np.abs(robot.link_transforms(q) - T0).reshape(robot.num_links, -1).max(1) > 1e-6
    parts: list[list[int]] = [[] for _ in range(robot.dof + 1)]
    for k in range(robot.num_links):
        js = np.flatnonzero(moved[:, k])
        parts[0 if len(js) == 0 else 1 + max(js, key=depth)].append(k)
    return parts


def true_tree_net(robot, norm: Normalizer | None = None, hidden: int = 8, layers: int = 1) -> FastSDFNet:
    """A fast network set to the robot's true tree, each part a ball (centre: the centre of its
    links' surface at q = 0; radius: their RMS distance from it) with a zero residual."""
    import trimesh

    norm = norm or normalizer_of(robot)
    s = urdf_structure(robot)
    net = FastSDFNet(norm, FastConfig(hidden=hidden, layers=layers, fourier_bands=2))
    links = part_links(robot, s)
    with_shape = {sh.link for sh in robot.visual_shapes}
    centres, radii = [], []
    for k, ls in enumerate(links):
        ls = [l for l in ls if l in with_shape]
        if not ls:  # a part without geometry: a 1 mm ball at its joint
            centres.append(np.asarray(s.joints[k - 1].point_m) if k else norm.center_m)
            radii.append(0.001)
            continue
        p = np.asarray(trimesh.sample.sample_surface(robot.posed_mesh(np.zeros(robot.dof), links=ls), 2000, seed=k)[0])
        c = (p.min(0) + p.max(0)) / 2
        centres.append(c)
        radii.append(float(np.sqrt(np.mean(np.sum((p - c) ** 2, 1)))))
    f32 = dict(dtype=torch.float32)
    with torch.no_grad():
        net.chain.set_tree([j.parent for j in s.joints], [j.kind == "prismatic" for j in s.joints])
        net.chain.axis_raw.copy_(torch.tensor(np.array([j.axis for j in s.joints]), **f32))
        net.chain.point.copy_(torch.tensor(norm.points_to_net(np.array([j.point_m for j in s.joints])), **f32))
        net.shapes.bound_center.copy_(torch.tensor(norm.points_to_net(np.array(centres)), **f32)[:, None])
        r = torch.tensor(norm.distance_to_net(np.array(radii)), **f32)
        net.shapes.bound_log_radius.copy_(torch.log(r)[:, None])
        net.shapes.max_radius.copy_(torch.maximum(1.75 * r, r + norm.distance_to_net(0.02))[:, None])  # as a run's
        net.shapes.weights[-1].zero_()
    return net


def tree_dataset(robot, out: Path, poses: int, seed: int = 0, damage=None):
    """A tiny simulated dataset (the rig fitted to the robot, 160 x 120 images, 1024 points)."""
    from selfmodel.data.collect_job import collect_dataset, rig_for

    rig = rig_for(robot, points_per_pose=1024)
    rig = replace(rig, cameras=tuple(replace(c, width=160, height=120) for c in rig.cameras))
    return collect_dataset(out, robot, poses, rig=rig, seed=seed, shard_size=25, progress=False, damage=damage)


def true_tree_run(dataset_path: Path, out: Path, robot) -> Path:
    """A run folder of ``dataset_path`` whose weights are :func:`true_tree_net` (its record as
    the training loop writes it; tiny batches for a fine-tuning from it)."""
    from selfmodel.data import Dataset
    from selfmodel.model.registry import build_model
    from selfmodel.run import RUN_FORMAT, RUN_VERSION, RunFolder
    from selfmodel.train import preset_config
    from selfmodel.train.checkpoint import save_tensors, write_run
    from selfmodel.train.loop import dataset_fingerprint

    ds = Dataset(dataset_path)
    norm = ds.normalizer
    net = true_tree_net(robot, norm)
    out.mkdir(parents=True)
    cfg = preset_config("fast", steps=1, poses_per_step=2, points_per_pose=256, threads=1)
    cfg = replace(cfg, fast=replace(cfg.fast, calibrate_cameras=False, bf16=False))
    record = {
        "format": RUN_FORMAT, "version": RUN_VERSION, "preset": "fast", "model_config": asdict(net.cfg),
        "train_config": json.loads(json.dumps(asdict(cfg))), "normalizer": norm.to_dict(),
        "robot": ds.manifest["robot"], "joint_names": list(ds.joint_names),
        "dataset": {**RunFolder(out).dataset_location(ds.path), **dataset_fingerprint(ds)},
        "split": {k: v.tolist() for k, v in ds.split.items()}, "status": {"step": 0, "seconds": 0.0, "done": True},
    }
    build_model("fast", norm, record["model_config"]).load_state_dict(net.state_dict())  # the record fits the weights
    write_run(out, record)
    save_tensors(RunFolder(out).weights, net.state_dict())
    return out


_RUNS: dict[str, tuple[Path, Path]] = {}


def tree_run(name: str, cache: Path, root: Path) -> tuple[Path, Path]:
    """(dataset, run folder) of a built-in tree robot: 24 poses and :func:`true_tree_run`, made
    once per session under ``root``."""
    if name not in _RUNS:
        robot, _ = tree_robot(name, cache)
        ds = tree_dataset(robot, root / f"{name}-data", 24)
        _RUNS[name] = (ds.path, true_tree_run(ds.path, root / f"{name}-run", robot))
    return _RUNS[name]


@pytest.fixture(scope="session")
def tree_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("tree_runs")

