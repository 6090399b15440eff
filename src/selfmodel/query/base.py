"""The one interface every self-model implements: ``sdf(x, q)`` in world units.

A :class:`SelfModel` answers, for world points ``x`` (metres) and joint angles ``q``
(radians), the signed distance from ``x`` to the robot's body at ``q`` (metres, negative
inside). Learned models and the exact oracle (:class:`selfmodel.query.OracleSelfModel`)
share this wrapper, so the planner, the diagnosis and the evaluation never care which one
they hold.

Array conventions of the public methods:

* ``points_world_m``: ``(N, 3)`` points shared by every pose, or ``(B, N, 3)`` points per pose.
* ``joints_rad``: ``(dof,)`` one pose, or ``(B, dof)`` a batch of poses: radians, and metres for
  a prismatic joint (:attr:`SelfModel.joint_kinds` says which).
* The result of :meth:`SelfModel.sdf` is ``(B, N)``, or ``(N,)`` when the points are 2-D and
  the joints 1-D. ``(B, N, 3)`` points with ``(dof,)`` joints evaluate every point set at that
  one pose and give ``(B, N)``.
* numpy (or lists) in -> numpy ``float64`` out. A torch tensor in (points or joints) -> a torch
  tensor out, with the dtype and device of the torch points (else of the torch joints), and
  differentiable w.r.t. the torch inputs as far as the subclass is (see its docstring).

Bad input (wrong shapes, a wrong number of joints, NaN or infinity) raises
:class:`selfmodel.errors.SelfModelError` with a one-line message.
"""

from __future__ import annotations

import abc
from typing import Any, Sequence

import numpy as np
import torch

from ..errors import SelfModelError
from ..model.structure import KinematicStructure
from ..robots.robot import RobotSpec
from .meshing import mesh_from_sdf


class SelfModel(abc.ABC):
    """Signed distance of the robot's body as a function of world points and joint angles.

    Subclasses implement :meth:`_sdf` and :meth:`_kinematic_features` on validated torch
    tensors (of :attr:`compute_dtype`, on :attr:`device`) and the properties :attr:`dof`,
    :attr:`joint_names`, :attr:`bounds_m` and :attr:`joint_limits_rad` (and, for a model of a
    named robot, :attr:`robot_spec`); this class does the input checks and the numpy/torch
    conversions, and builds :meth:`occupied`, :meth:`kinematic_features` and :meth:`mesh` on top.
    """

    compute_dtype: torch.dtype = torch.float32
    """The dtype of the tensors :meth:`_sdf` receives."""

    def __init__(self) -> None:
        self._device = torch.device("cpu")
        self._joint_kinds: tuple[str, ...] | None = None

    # ----- what a subclass provides ---------------------------------------------------------
    @property
    @abc.abstractmethod
    def dof(self) -> int:
        """Number of active joints."""

    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """Names of the active joints, in the order of every joint vector."""

    @property
    @abc.abstractmethod
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Scene bounds: (min corner (3,), max corner (3,)) in world metres."""

    @property
    @abc.abstractmethod
    def joint_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint limits: (lower (dof,), upper (dof,)) float64 radians, in :attr:`joint_names` order.

        The box the planners and the diagnosis search in (a learned model: its normalizer's
        limits, the ones it was trained within; the oracle: its robot's)."""

    @property
    def robot_spec(self) -> RobotSpec:
        """The robot this model is of (name, URDF, active joints): what datasets are checked
        against. A model that is of no named robot (a toy) raises :class:`SelfModelError`."""
        raise SelfModelError(f"{type(self).__name__} does not say which robot it is of")

    @abc.abstractmethod
    def _sdf(self, p_world: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Signed distance (B, N), metres, of points ``p_world`` (B, N, 3) at joints ``q`` (B, dof)."""

    @abc.abstractmethod
    def _kinematic_features(self, q: torch.Tensor) -> torch.Tensor:
        """Pose features (B, F) of joints ``q`` (B, dof); what each model means by it is in its docstring."""

    def _move_to(self, device: torch.device) -> None:
        """Move the model's tensors to ``device`` (called by :meth:`to`); nothing by default."""

    # ----- device ------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        """Where the model computes (CPU unless moved with :meth:`to`)."""
        return self._device

    def to(self, device: str | torch.device) -> "SelfModel":
        """Compute on ``device`` from now on. Returns the model itself."""
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError) as e:
            raise SelfModelError(f"unknown device {device!r}: {e}") from None
        try:
            self._move_to(dev)
        except (RuntimeError, AssertionError) as e:  # torch raises AssertionError for a build without CUDA
            self._move_to(self._device)
            raise SelfModelError(f"cannot compute on device {device!r}: {e}") from None
        self._device = dev
        return self

    # ----- queries -----------------------------------------------------------------------------
    def sdf(self, points_world_m: Any, joints_rad: Any, return_bound: bool = False):
        """Signed distance (metres, negative inside) of world points at joint angles.

        Args:
            points_world_m: (N, 3) or (B, N, 3) world points, metres.
            joints_rad: (dof,) or (B, dof) joint angles, radians.
            return_bound: also return an error bound (metres, same shape): the true signed
                distance lies within ``sdf +- bound`` for at least the model's calibrated share
                of points near the body (95% for a learned ``fast`` model; see
                :mod:`selfmodel.train.evidence`); large where the body was never observed, 0
                for the exact oracle. The bound is not differentiable.

        Returns:
            (B, N), or (N,) for (N, 3) points with (dof,) joints; numpy float64 for numpy
            input, a torch tensor (dtype and device of the torch input) for torch input.
            With ``return_bound``: a pair ``(sdf, bound)``.
        """
        p_world, q, out = self._prepare(points_world_m, joints_rad)
        B, N = p_world.shape[:2]
        if B == 0 or N == 0:
            d = p_world.new_zeros((B, N))
            return (out(d), out(d.clone())) if return_bound else out(d)
        if return_bound:
            d, b = self._sdf_and_bound(p_world, q)
            return out(d), out(b)
        d = self._sdf(p_world, q)
        if d.shape != (B, N):
            raise RuntimeError(f"{type(self).__name__}._sdf returned shape {tuple(d.shape)}, expected {(B, N)}")
        return out(d)

    def _sdf_and_bound(self, p_world: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(SDF, error bound), both (B, N) metres. Models without a bound raise."""
        raise SelfModelError(f"{type(self).__name__} has no error bound")

    @property
    def has_bound(self) -> bool:
        """Whether :meth:`sdf` can return an error bound (``return_bound=True``)."""
        return False

    def occupied(self, points_world_m: Any, joints_rad: Any, margin: float = 0.0) -> np.ndarray | torch.Tensor:
        """Whether each point is in the body grown by ``margin`` metres (``sdf <= margin``).

        Shapes and array types as :meth:`sdf`; the result is boolean.
        """
        try:
            margin = float(margin)
        except (TypeError, ValueError):
            raise SelfModelError(f"margin must be a number of metres; got {margin!r}") from None
        if not np.isfinite(margin):
            raise SelfModelError("margin must be finite")
        d = self.sdf(points_world_m, joints_rad)
        return d <= margin

    @property
    def joint_kinds(self) -> tuple[str, ...]:
        """'revolute' or 'prismatic' for each joint (:attr:`joint_names` order): whether its value
        is an angle (radians) or a length (metres). A property of the robot's joints, not of the
        model's belief: the type its robot's URDF declares (a continuous joint turns); for a model
        of no named robot, the types of its :meth:`structure`; without either, all revolute."""
        if self._joint_kinds is None:
            self._joint_kinds = self._read_joint_kinds()
        return self._joint_kinds

    def _read_joint_kinds(self) -> tuple[str, ...]:
        import xml.etree.ElementTree as ET

        try:
            spec = self.robot_spec
        except SelfModelError:
            spec = None
        if spec is not None:
            try:
                declared = {j.get("name"): j.get("type") for j in ET.parse(spec.urdf_path).getroot().iter("joint")}
            except (OSError, ET.ParseError):
                declared = {}
            if all(n in declared for n in self.joint_names):
                return tuple("prismatic" if declared[n] == "prismatic" else "revolute" for n in self.joint_names)
        try:
            return tuple(j.kind for j in self.structure().joints)
        except SelfModelError:
            return ("revolute",) * self.dof

    def structure(self) -> KinematicStructure:
        """The model's kinematic tree (parent, type, axis and point of every joint; see
        :mod:`selfmodel.model.structure`). Models without learned joints raise
        :class:`SelfModelError`."""
        raise SelfModelError(f"{type(self).__name__} has no kinematic structure to describe")

    @property
    def parts(self) -> int:
        """How many rigid parts :meth:`part_sdf` answers for (0: the model has no parts)."""
        return 0

    def part_sdf(self, points_home_m: Any, part: int) -> np.ndarray | torch.Tensor:
        """SDF (N,) metres of one rigid part alone at its points (N, 3) in its home frame
        (the world frame at q = 0; part 0 is the base, part j + 1 is moved by joint j).
        numpy in -> numpy out, torch in -> torch out. Models without parts raise."""
        raise SelfModelError(f"{type(self).__name__} has no rigid parts")

    def kinematic_features(self, joints_rad: Any) -> np.ndarray | torch.Tensor:
        """The model's features of a pose: (dof,) -> (F,); (B, dof) -> (B, F).

        numpy in -> numpy float64 out; torch in -> torch out (the input's dtype and device).
        What the features are depends on the model (see the subclass).
        """
        q, single, ref = self._check_joints(joints_rad)
        f = self._kinematic_features(q)
        if ref is None:
            f = f.detach().cpu().numpy().astype(np.float64)
        else:
            f = f.to(device=ref.device, dtype=_float_dtype(ref))
        return f[0] if single else f

    def mesh(
        self,
        joints_rad: Any,
        resolution: int = 128,
        bounds: Sequence[Sequence[float]] | None = None,
        coarse_factor: int = 4,
    ):
        """The body at one pose as a closed triangle mesh (world metres), by marching cubes on
        the SDF, coarse to fine (:func:`selfmodel.query.meshing.mesh_from_sdf`).

        The SDF is sampled on a regular grid with isotropic spacing
        ``max(hi - lo) / (resolution - 1)`` over ``bounds`` (default :attr:`bounds_m`), first
        every ``coarse_factor`` steps, then at full resolution in the coarse cells that can
        hold the surface; one layer of positive values pads the grid, so that a body cut by
        the bounds still gives a closed surface.

        Args:
            joints_rad: (dof,) or (1, dof) joint angles, radians.
            resolution: samples along the longest side of the bounds (>= 8).
            bounds: (min corner, max corner) in world metres.
            coarse_factor: fine steps per coarse step (1: dense evaluation).

        Returns:
            trimesh.Trimesh whose faces wind counter-clockwise seen from outside (outward
            normals, positive volume).
        """
        q, _, _ = self._check_joints(joints_rad)
        if q.shape[0] != 1:
            raise SelfModelError(f"mesh takes one pose; got {q.shape[0]} poses")
        lo, hi = self._check_bounds(self.bounds_m if bounds is None else bounds)

        def sdf(p_world: torch.Tensor) -> torch.Tensor:
            return self._sdf(p_world[None], q)[0]

        return mesh_from_sdf(sdf, lo, hi, resolution, coarse_factor, device=self.device, dtype=self.compute_dtype)

    # ----- input checks ---------------------------------------------------------------------------
    def _to_tensor(self, x: Any, what: str) -> torch.Tensor:
        """``x`` as a tensor of :attr:`compute_dtype` on :attr:`device` (differentiable for tensors)."""
        if isinstance(x, torch.Tensor):
            if x.is_complex():
                raise SelfModelError(f"{what} must be real numbers")
            return x.to(device=self.device, dtype=self.compute_dtype)
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise SelfModelError(f"{what} must be numbers") from None
        return torch.as_tensor(a, dtype=self.compute_dtype, device=self.device)

    def _check_joints(self, joints_rad: Any) -> tuple[torch.Tensor, bool, torch.Tensor | None]:
        """Joints as (B, dof), whether they were one pose, and the torch input (None for numpy)."""
        q = self._to_tensor(joints_rad, "joint values")
        single = q.ndim == 1
        if single:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.dof:
            got = f"shape {tuple(q.shape[1:] if single else q.shape)}" if q.ndim != 2 else f"{q.shape[1]} joint values"
            raise SelfModelError(
                f"the model has {self.dof} joints ({', '.join(self.joint_names)}); got {got}"
            )
        if not bool(torch.isfinite(q).all()):
            raise SelfModelError("joint values contain NaN or infinity")
        return q, single, joints_rad if isinstance(joints_rad, torch.Tensor) else None

    def _prepare(self, points_world_m: Any, joints_rad: Any):
        """Validated (B, N, 3) points, (B, dof) joints, and the function that shapes the result."""
        p = self._to_tensor(points_world_m, "points")
        if p.ndim not in (2, 3) or p.shape[-1] != 3:
            raise SelfModelError(f"points must have shape (N, 3) or (B, N, 3); got {tuple(p.shape)}")
        # a finite sum means every element is finite (one pass fewer over a large query)
        if not bool(torch.isfinite(p.sum())) and not bool(torch.isfinite(p).all()):
            raise SelfModelError("points contain NaN or infinity")
        q, single_pose, _ = self._check_joints(joints_rad)
        squeeze = p.ndim == 2 and single_pose
        if p.ndim == 2:
            p = p[None].expand(q.shape[0], -1, -1)
        elif single_pose:
            q = q.expand(p.shape[0], -1)
        elif p.shape[0] != q.shape[0]:
            raise SelfModelError(f"points are given for {p.shape[0]} poses but joints for {q.shape[0]}")

        ref = next((x for x in (points_world_m, joints_rad) if isinstance(x, torch.Tensor)), None)

        def out(d: torch.Tensor) -> np.ndarray | torch.Tensor:
            if squeeze:
                d = d[0]
            if ref is None:
                return d.detach().cpu().numpy().astype(np.float64)
            return d.to(device=ref.device, dtype=_float_dtype(ref))

        return p, q, out

    @staticmethod
    def _check_bounds(bounds: Any) -> tuple[np.ndarray, np.ndarray]:
        try:
            b = np.asarray([np.asarray(bounds[0], float), np.asarray(bounds[1], float)])
        except (TypeError, ValueError, IndexError):
            raise SelfModelError("bounds must be (min corner, max corner), two 3-vectors in metres") from None
        if b.shape != (2, 3) or not np.all(np.isfinite(b)):
            raise SelfModelError("bounds must be (min corner, max corner), two finite 3-vectors in metres")
        if np.any(b[1] <= b[0]):
            raise SelfModelError(f"bounds are empty: min {b[0].tolist()} max {b[1].tolist()}")
        return b[0], b[1]


def _float_dtype(t: torch.Tensor) -> torch.dtype:
    return t.dtype if t.is_floating_point() else torch.get_default_dtype()
