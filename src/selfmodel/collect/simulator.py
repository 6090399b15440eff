"""The simulated rig: a robot posed in PyBullet, seen by the depth cameras, fused.

The floor is never loaded, so it is hidden from the cameras. With sensor noise on, every
camera carries a fixed calibration error (seeded per dataset): it renders from its true,
perturbed pose, and its points are placed with the nominal pose, as a real miscalibrated
camera would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..robots import Robot
from .fusion import DepthView, fuse_depth_views
from .rig import TINYRENDERER_PIXEL_OFFSET, RigConfig, perturb_pose, render_depth


@dataclass
class Observation:
    """One fused observation and its ground truth."""

    q_rad: np.ndarray
    """(dof,) commanded joint angles."""
    points_m: np.ndarray
    """(N, 3) world points."""
    normals: np.ndarray
    """(N, 3) unit outward normals."""
    n_voxels: int
    """Distinct voxels seen (before the fixed-count selection)."""
    T_world_link: np.ndarray
    """(L, 4, 4) ground-truth link frames."""
    ee_m: np.ndarray
    """(3,) ground-truth end-effector point."""
    camera: np.ndarray | None = None
    """(N,) uint8: the index of the rig camera that saw each point."""


def pose_rng(seed: int, index: int) -> np.random.Generator:
    """The random stream of pose ``index`` of a dataset made with ``seed``: the same pose
    gets the same joints and noise whatever the number of workers or a resume."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0, int(index)]))


def calibration_rng(seed: int, camera: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 1, int(camera)]))


class Simulator:
    """Renders and fuses observations of one robot with one rig."""

    def __init__(self, robot: Robot, rig: RigConfig, bounds_m: tuple[np.ndarray, np.ndarray], seed: int = 0):
        rig.validate()
        self.robot, self.rig, self.seed = robot, rig, seed
        self.bounds_m = (np.asarray(bounds_m[0], float), np.asarray(bounds_m[1], float))
        self.T_nominal = [c.T_world_camera() for c in rig.cameras]
        if rig.noise.enabled:
            self.T_true = [
                perturb_pose(T, calibration_rng(seed, i), rig.noise.extrinsic_rot_deg, rig.noise.extrinsic_trans_m)
                for i, T in enumerate(self.T_nominal)
            ]
        else:
            self.T_true = self.T_nominal

    def render(self, q_rad: np.ndarray) -> list[DepthView]:
        """Depth views of the robot at ``q_rad`` (dof,), with the believed camera poses."""
        self.robot.set_joints(np.asarray(q_rad, float))
        pb, cid = self.robot._pb, self.robot.client_id
        return [
            DepthView(render_depth(pb, cid, cam, Tt), cam, Tn, TINYRENDERER_PIXEL_OFFSET)
            for cam, Tt, Tn in zip(self.rig.cameras, self.T_true, self.T_nominal)
        ]

    def observe(self, q_rad: np.ndarray, rng: np.random.Generator) -> Observation:
        """Observe the robot at the commanded (read) joints ``q_rad``. With a joint lag
        (``rig.noise.joint_lag_s``), the body is rendered where the moving arm is when the frame
        is taken, ``q + lag * speed``; the observation keeps the reading, and its ground truth
        (link frames, EE point) is of the rendered body."""
        q = self.robot.check_joints(q_rad)[0]
        q_seen = q
        lag = self.rig.noise.joint_lag_s
        if lag > 0:
            lo_q, hi_q = self.robot.q_lower_rad, self.robot.q_upper_rad
            speed = rng.uniform(-1.0, 1.0, q.shape) * self.rig.noise.joint_speed_rad_s
            q_seen = np.clip(q + lag * speed, lo_q, hi_q)
        views = self.render(q_seen)
        noise = self.rig.noise if self.rig.noise.enabled else None
        P, N, nv, C = fuse_depth_views(views, *self.bounds_m, self.rig.fusion, rng, noise, return_camera=True)
        T = self.robot.link_transforms(q_seen)
        Te = T[self.robot.ee_link_index]
        ee = Te[:3, :3] @ self.robot.ee_offset_m + Te[:3, 3]
        return Observation(q, P, N, nv, T, ee, C)

    def sample_and_observe(self, index: int) -> Observation:
        """Pose ``index`` of the dataset: a valid random configuration, observed."""
        rng = pose_rng(self.seed, index)
        q = self.robot.sample_valid(1, rng, self.bounds_m)[0]
        return self.observe(q, rng)
