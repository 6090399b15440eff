"""A trained self-model behind the :class:`SelfModel` interface, loaded from a run folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import SelfModelError
from ..model.registry import build_model
from ..model.structure import KinematicStructure
from ..normalizer import Normalizer
from ..robots.robot import RobotSpec
from ..run import RunFolder, RunRecord
from ..train.checkpoint import load_tensors, load_tensors_with_metadata, save_tensors
from ..train.evidence import Evidence, gap
from .base import SelfModel


class LearnedSelfModel(SelfModel):
    """``sdf(points_world_m, joints_rad)`` of a trained network (preset ``fast`` or ``paper``).

    Differentiable w.r.t. points and joints. Points outside the scene bounds get
    ``sdf(clamp(p)) + |p - clamp(p)|``, where ``clamp`` projects onto the bounds box: the body
    lies inside the bounds, so this is an upper bound of the distance to it that is exact
    along the box's normals and continuous at the boundary.

    :meth:`kinematic_features` is the network's per-pose branch: for ``fast`` the poses of
    its learned rigid parts (12 numbers a part), for ``paper`` the 128 outputs of the
    kinematic network. :attr:`joint_limits_rad` are the normalizer's (the limits it was
    trained within); :attr:`record` is the run's record (None for a network not loaded from a
    run folder).
    """

    def __init__(self, net: torch.nn.Module, normalizer: Normalizer, joint_names, preset: str,
                 record: RunRecord | None = None):
        super().__init__()
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.normalizer = normalizer
        self._joint_names = tuple(joint_names)
        self.preset = preset
        self.record = record
        lo = torch.tensor(normalizer.bounds_min_m, dtype=torch.float32)
        hi = torch.tensor(normalizer.bounds_max_m, dtype=torch.float32)
        self._lo, self._hi = lo, hi
        self.evidence: Evidence | None = None
        """Where the body was seen and the calibrated error bound (fast runs; None: no bound)."""
        self.run_folder: RunFolder | None = None
        """The run folder the model was loaded from (None: built in memory)."""

    # ----- loading ------------------------------------------------------------------------
    @classmethod
    def load(cls, run_dir: str | Path, device: str = "cpu", record: RunRecord | None = None) -> "LearnedSelfModel":
        """The model of the run folder ``run_dir`` (``record``: its run.json, when already read)."""
        run = RunFolder(run_dir)
        rec = record if record is not None else run.read()
        net = build_model(rec.preset, rec.normalizer, rec.model_config)
        state = load_tensors(run.weights)
        try:
            net.load_state_dict(state)
        except RuntimeError as e:
            first = str(e).splitlines()[0] if str(e) else "mismatched tensors"
            raise SelfModelError(f"weights in {run.path} do not fit the {rec.preset} model: {first}") from None
        for k, v in state.items():
            if v.is_floating_point() and not torch.isfinite(v).all():
                raise SelfModelError(f"weights in {run.path} are corrupted: {k} holds NaN or infinity")
        model = cls(net, rec.normalizer, rec.joint_names, rec.preset, rec)
        model.run_folder = run
        if run.evidence.exists():
            try:
                model.evidence = Evidence.from_state(load_tensors(run.evidence))
            except (KeyError, IndexError, RuntimeError) as e:
                raise SelfModelError(f"the evidence file {run.evidence} is damaged: {str(e).splitlines()[0]}") from None
        return model.to(device)

    # ----- SelfModel ----------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return self.normalizer.dof

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.normalizer.bounds_min_m), np.asarray(self.normalizer.bounds_max_m)

    @property
    def joint_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array(self.normalizer.q_lower_rad, dtype=np.float64),
                np.array(self.normalizer.q_upper_rad, dtype=np.float64))

    @property
    def robot_spec(self) -> RobotSpec:
        if self.record is None:
            raise SelfModelError("this learned model was not loaded from a run folder: it does not say which robot it is of")
        return self.record.robot

    @property
    def has_bound(self) -> bool:
        return self.evidence is not None

    def _sdf_and_bound(self, p_world: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.evidence is None:
            raise SelfModelError("this model has no error bound (a paper-preset run, or a run trained before bounds "
                                 "existed: train it again, or continue it with --resume)")
        lo, hi = self._lo.to(p_world.dtype), self._hi.to(p_world.dtype)
        p_in = torch.maximum(torch.minimum(p_world, hi), lo)
        outside = (p_world - p_in).norm(dim=-1)
        x_net = self.normalizer.points_to_net(p_in).float()
        q_net = self.normalizer.joints_to_net(q).float()
        d_net, g = gap(self.net, self.evidence, x_net, q_net)
        d = self.normalizer.distance_to_world(d_net.to(p_world.dtype)) + outside
        b_net = self.evidence.bound(g, d_net)
        if self.baked:  # calibrated on the networks: add the most the grids depart from them
            b_net = b_net + self.net.shapes.baked_error.max().to(b_net.dtype)
        b = self.normalizer.distance_to_world(b_net).to(p_world.dtype)
        return d, b

    def structure(self) -> KinematicStructure:
        if self.preset != "fast":
            raise SelfModelError(f"a {self.preset}-preset model has no parts or joints (the paper's network is one "
                                 "black box): train the fast preset for a kinematic structure")
        try:
            return self.net.structure(self.joint_names, self.normalizer)
        except ValueError as e:
            raise SelfModelError(str(e)) from None

    @property
    def parts(self) -> int:
        return int(self.net.parts) if self.preset == "fast" else 0

    def part_sdf(self, points_home_m, part: int):
        if self.preset != "fast":
            raise SelfModelError(f"a {self.preset}-preset model has no rigid parts")
        if not isinstance(part, (int, np.integer)) or not 0 <= int(part) < self.parts:
            raise SelfModelError(f"part must be an integer in 0..{self.parts - 1}; got {part!r}")
        p = self._to_tensor(points_home_m, "points")
        if p.ndim != 2 or p.shape[-1] != 3:
            raise SelfModelError(f"points must have shape (N, 3); got {tuple(p.shape)}")
        if not torch.isfinite(p).all():
            raise SelfModelError("points contain NaN or infinity")
        ref = points_home_m if isinstance(points_home_m, torch.Tensor) else None
        x = self.normalizer.points_to_net(p.to(self.device).double()).float()
        with torch.no_grad() if ref is None or not ref.requires_grad else torch.enable_grad():
            d = self.normalizer.distance_to_world(self.net.shapes.single(int(part), x).double())
        if ref is None:
            return d.cpu().numpy()
        return d.to(device=ref.device, dtype=ref.dtype if ref.is_floating_point() else torch.float64)

    BAKE_RESOLUTION = 128
    """Grid nodes a side of :meth:`bake` (on the wx200: 2.8 mm spacing, values within 0.07 mm
    of the networks' on average near the body)."""

    def bake(self, resolution: int = BAKE_RESOLUTION, cache: bool = True) -> "LearnedSelfModel":
        """Tabulate every part's shape network on a grid in its own frame (``resolution``^3
        nodes over the part's ball and reach) and answer queries from the grids from now on:
        about twice the queries per second, differentiable as before, the values moved from the
        networks' by the interpolation error (the Queries benchmark measures both); the error
        bound (``return_bound``) grows by the largest departure found at random points near the
        parts. Takes a few seconds; with ``cache``, a model loaded from a run folder keeps the
        grids there (``baked.safetensors``, keyed by the part weights: remade when they change)
        and later bakes read them. Returns the model; :meth:`unbake` goes back to the networks."""
        if self.preset != "fast":
            raise SelfModelError(f"a {self.preset}-preset model has no part networks to bake (the paper's network is one black box)")
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 8 <= int(resolution) <= 512:
            raise SelfModelError(f"the bake resolution must be an integer in 8..512 (nodes a side); got {resolution!r}")
        shapes, n = self.net.shapes, int(resolution)
        path = self.run_folder.baked if cache and self.run_folder is not None else None
        key = shapes.shape_key() if path is not None else None
        if path is not None and path.exists():
            try:
                state, meta = load_tensors_with_metadata(path)
                if meta.get("shape_key") == key and meta.get("resolution") == str(n):
                    shapes.load_baked(state)
                    return self
            except (OSError, ValueError, RuntimeError, SelfModelError):
                pass  # a damaged or foreign cache is made again
        try:
            shapes.bake(n)
        except ValueError as e:
            raise SelfModelError(str(e)) from None
        if path is not None:
            try:
                save_tensors(path, shapes.baked_state(), {"shape_key": key, "resolution": str(n)})
            except OSError:
                pass  # a read-only run folder: the grids stay in memory
        return self

    def unbake(self) -> "LearnedSelfModel":
        """Answer queries from the part networks again (after :meth:`bake`)."""
        if self.preset == "fast":
            self.net.shapes.unbake()
        return self

    @property
    def baked(self) -> bool:
        """True after :meth:`bake` (queries read the part grids)."""
        return self.preset == "fast" and self.net.shapes.baked

    def _move_to(self, device: torch.device) -> None:
        if self.evidence is not None:
            self.evidence.to(device)
        self.net.to(device)
        self._lo, self._hi = self._lo.to(device), self._hi.to(device)

    def _sdf(self, p_world: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        lo, hi = self._lo.to(p_world.dtype), self._hi.to(p_world.dtype)
        # the common case, every point within the bounds, skips the clamp and the distance to the box
        # a reduction over every point per axis (strided) is 4x faster on the CPU than one
        # along the first axis of the (N, 3) array
        flat = p_world.reshape(-1, 3)
        within = True
        for i in range(3):
            low, high = torch.aminmax(flat[:, i])
            if not (bool(low >= lo[i]) and bool(high <= hi[i])):
                within = False
                break
        p_in = p_world if within else torch.clamp(p_world, lo, hi)
        outside = None if within else (p_world - p_in).norm(dim=-1)
        x_net = self.normalizer.points_to_net(p_in)
        q_net = self.normalizer.joints_to_net(q)
        d = self.normalizer.distance_to_world(self.net(x_net.float(), q_net.float()).to(p_world.dtype))
        return d if outside is None else d + outside

    def _kinematic_features(self, q: torch.Tensor) -> torch.Tensor:
        return self.net.kinematic_features(self.normalizer.joints_to_net(q).float())
