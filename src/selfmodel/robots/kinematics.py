"""Exact, batched, differentiable forward kinematics of a :class:`~selfmodel.robots.Robot` in torch.

:class:`~selfmodel.robots.Robot` takes its link frames from PyBullet (numpy, one pose at a
time), so nothing computed from them has a gradient w.r.t. the joints. :class:`TorchKinematics`
computes the same link frames in torch by the product-of-exponentials formula

    T_world_link_k(q) = exp(xi_1 q_1) ... exp(xi_j q_j) T_world_link_k(0)     (j: the active joints above link k)

where ``T_world_link_k(0)`` are PyBullet's link frames at the home pose (active joints 0, held
joints at their held values) and ``xi_j`` is joint j's world twist at the home pose (its axis
through the origin of its child link frame, both read from PyBullet). That is exact for revolute
and prismatic joints (to float64 rounding; checked against PyBullet in the tests), batched over
poses, and differentiable. :class:`selfmodel.query.oracle.DifferentiableOracle` is the exact
oracle with these frames.

This is ground truth: it is for the oracle upper bound and for scoring, never a learned model.
"""

from __future__ import annotations

import numpy as np
import torch

from .._quiet import import_pybullet
from ..errors import SelfModelError
from .robot import Robot


def _skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    return torch.stack(
        [torch.stack([z, -zz, y], -1), torch.stack([zz, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


class TorchKinematics:
    """Link frames and end-effector point of a robot as a differentiable function of the joints.

    Args:
        robot: the robot (its PyBullet client is read once, at construction).
        dtype: torch dtype of the results (float64 by default: exact to rounding).
    """

    def __init__(self, robot: Robot, dtype: torch.dtype = torch.float64) -> None:
        pb, _ = import_pybullet()
        body, cid = robot.body_id, robot.client_id
        self.dof = robot.dof
        self.num_links = robot.num_links
        self.dtype = dtype
        name_to_joint, info = {}, {}
        for j in range(pb.getNumJoints(body, physicsClientId=cid)):
            ji = pb.getJointInfo(body, j, physicsClientId=cid)
            name_to_joint[ji[1].decode()] = j
            info[j] = ji
        parent = [-1] + [info[j][16] + 1 for j in range(self.num_links - 1)]
        T0 = robot.link_transforms(np.zeros(robot.dof))
        axes, points, prismatic, child = [], [], [], []
        for name in robot.joint_names:
            j = name_to_joint[name]
            ji = info[j]
            if ji[2] not in (pb.JOINT_REVOLUTE, pb.JOINT_PRISMATIC):
                raise SelfModelError(f"joint {name!r} is neither revolute nor prismatic")
            k = j + 1  # child link in our indexing (0 = base)
            a_local = np.asarray(ji[13], dtype=np.float64)
            n = np.linalg.norm(a_local)
            if n == 0:
                raise SelfModelError(f"joint {name!r} has a zero axis")
            axes.append(T0[k, :3, :3] @ (a_local / n))
            points.append(T0[k, :3, 3])
            prismatic.append(ji[2] == pb.JOINT_PRISMATIC)
            child.append(k)
        # which active joints move each link (ancestors, root first)
        chains = []
        for k in range(self.num_links):
            anc, a = [], k
            while a > 0:
                anc.append(a)
                a = parent[a]
            chains.append([i for i, c in enumerate(child) if c in anc][::-1])
        # sort joint indices by depth so the product runs root -> leaf
        depth = {c: 0 for c in child}
        for c in child:
            a = c
            while a > 0:
                depth[c] += 1
                a = parent[a]
        self._chains = [sorted(ch, key=lambda i: depth[child[i]]) for ch in chains]
        self._T0 = torch.as_tensor(T0, dtype=dtype)
        self._axes = torch.as_tensor(np.asarray(axes), dtype=dtype)
        self._points = torch.as_tensor(np.asarray(points), dtype=dtype)
        self._prismatic = list(prismatic)
        self.ee_link_index = robot.ee_link_index
        self._ee_offset = torch.as_tensor(robot.ee_offset_m, dtype=dtype)

    def to(self, device: torch.device | str) -> "TorchKinematics":
        self._T0, self._axes, self._points = (x.to(device) for x in (self._T0, self._axes, self._points))
        self._ee_offset = self._ee_offset.to(device)
        return self

    def _joint_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) -> (B, dof, 4, 4): exp(xi_j q_j), each joint alone."""
        B = q.shape[0]
        a = self._axes.to(q.device, q.dtype)  # (dof, 3)
        p = self._points.to(q.device, q.dtype)
        K = _skew(a)  # (dof, 3, 3)
        th = q[..., None, None]  # (B, dof, 1, 1)
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        R = eye + torch.sin(th) * K + (1 - torch.cos(th)) * (K @ K)  # Rodrigues
        t = p - (R @ p[..., None])[..., 0]  # rotation about the axis through p
        pri = torch.tensor(self._prismatic, device=q.device)
        if bool(pri.any()):
            R = torch.where(pri[None, :, None, None], eye.expand_as(R), R)
            t = torch.where(pri[None, :, None], a * q[..., None], t)
        T = torch.zeros(B, self.dof, 4, 4, dtype=q.dtype, device=q.device)
        T[..., :3, :3] = R
        T[..., :3, 3] = t
        T[..., 3, 3] = 1.0
        return T

    def link_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """World frames ``T_world_link`` (B, L, 4, 4) of joints ``q`` (B, dof), differentiable."""
        E = self._joint_transforms(q)
        T0 = self._T0.to(q.device, q.dtype)
        out = []
        for k in range(self.num_links):
            T = T0[k].expand(q.shape[0], 4, 4)
            for j in reversed(self._chains[k]):
                T = E[:, j] @ T
            out.append(T)
        return torch.stack(out, 1)

    def ee_position(self, q: torch.Tensor) -> torch.Tensor:
        """End-effector point (B, 3), world metres, of joints ``q`` (B, dof), differentiable."""
        T = self._ee_link_transform(q)
        off = self._ee_offset.to(q.device, q.dtype)
        return (T[:, :3, :3] @ off[:, None])[..., 0] + T[:, :3, 3]

    def _ee_link_transform(self, q: torch.Tensor) -> torch.Tensor:
        E = self._joint_transforms(q)
        T = self._T0[self.ee_link_index].to(q.device, q.dtype).expand(q.shape[0], 4, 4)
        for j in reversed(self._chains[self.ee_link_index]):
            T = E[:, j] @ T
        return T


__all__ = ["TorchKinematics"]
