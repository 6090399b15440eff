"""The fast self-model: a union of rigid parts moved by a learned kinematic tree.

Assumptions (what the model knows, and what it does not):
- it knows that the body is a tree of rigid parts joined by one revolute or prismatic joint
  per entry of the joint vector;
- it does NOT know which joint carries which, whether a joint turns or slides, where the
  joints are, which way their axes point, or any part's shape: the tree and the joint types
  are found from joint values and observed clouds before training
  (:mod:`selfmodel.train.chain_init`), and the joint axes and points (a twist per joint, as in
  the product-of-exponentials formula) and one signed-distance network per part are learned
  from them.

Part 0 is the static base; part j + 1 moves with joint j and with every joint on its path
from the base. At joint values q (radians; metres for a prismatic joint) part k has pose
``T_k(q) = exp(xi_a q_a) ... exp(xi_j q_j)`` along that path (its frame is the world frame at
q = 0), and the body's SDF is the minimum over parts of each part's SDF at the point brought
back to that part's home frame. A serial chain is the tree whose joint j carries joint j + 1.
Per-pose work (the tree) is done once per pose; per-point work is one small MLP per part,
batched over parts.

Everything here works in network units (see :class:`selfmodel.normalizer.Normalizer`): the
point map is isotropic, so rigid motions and distances carry over unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..normalizer import Normalizer


@dataclass(frozen=True)
class FastConfig:
    """Architecture of the fast model."""

    hidden: int = 64
    """Width of each part's SDF network."""
    layers: int = 3
    """Hidden layers of each part's SDF network."""
    fourier_bands: int = 6
    """Octaves of the Fourier features of a part-frame point (frequencies pi * 2^0 .. 2^(L-1))."""
    part_sharpness: float = 0.0
    """0: hard minimum over parts (exact union). > 0: soft minimum with this sharpness (in
    1 / network units); biases distances by up to ln(parts) / sharpness."""
    kinematics: str = "chain"
    """'chain': a learned kinematic tree of revolute and prismatic joints (an axis and a point
    per joint; the tree and the types found by :mod:`selfmodel.train.chain_init`); 'mlp': each part's pose is a small network
    of (sin q, cos q) (no chain assumed; much less accurate, kept for comparison)."""
    parts: int = 0
    """Rigid parts (0: dof + 1)."""
    kin_hidden: int = 128
    """Width of the pose network ('mlp')."""
    residual_reach: float = 0.13
    """How far (network units: half the scene's longest side is 1; 0.13 is 6 cm for the
    wx200) outside its ball a part's residual network acts; 0: everywhere."""


def _silu(h: torch.Tensor) -> torch.Tensor:
    """SiLU, in place when no gradient will flow through ``h`` (a query: one allocation fewer)."""
    return torch.nn.functional.silu(h, inplace=not h.requires_grad)


_MIN_SQUARE = 1e-12
"""Floor of a squared ball distance (network units^2): its root, 1e-6, is half a micrometre on
the wx200."""


def _exact(x: torch.Tensor):
    """A context in which ``x``'s device computes in full precision even under autocast: the
    coordinate path (part poses, points in a part's frame, ball distances) stays fp32 in a
    bf16 training step, and only the part networks' products run in bf16 (bf16 keeps about
    three significant digits: a coordinate of 1 network unit would be quantized by 4e-3, 2 mm
    on the wx200)."""
    return torch.autocast(x.device.type, enabled=False)


def _fade(ball: torch.Tensor, reach: float) -> torch.Tensor:
    """Weight of a part's residual at ball distance ``ball``: 1 within ``reach`` of the ball's
    surface, a smoothstep down to 0 at ``2 reach``."""
    t = ((2.0 * reach - ball) / reach).clamp(0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices about unit ``axis`` (..., 3) by ``angle`` (...) -> (..., 3, 3):
    Rodrigues' ``c I + s [a]x + (1 - c) a a^T`` as three whole-matrix terms (the same values as
    entry by entry, in about a fifth of the tensor operations; in an interleaved A/B the touch
    searches, whose small batches are paced by the number of operations, gained 2-3%)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis.shape[:-1], 3, 3)
    c, s = torch.cos(angle)[..., None, None], torch.sin(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return c * eye + s * cross + (1 - c) * (axis.unsqueeze(-1) * axis.unsqueeze(-2))


class ChainKinematics(nn.Module):
    """Learned kinematic tree of revolute and prismatic joints: per joint a unit axis, a point
    on the axis (revolute), its parent joint and its type (home frame = world at q = 0).

    Part ``j + 1`` is carried by joint ``j``, which is carried by part ``parent[j] + 1`` (part 0:
    the static base). A revolute joint turns its part about the line through ``point`` along
    ``axis``; a prismatic one slides it along ``axis``. The part poses are the products of
    exponentials along each part's path from the base, so a serial chain (``parent[j] = j - 1``,
    the default) is the special case. The tree and the types are buffers (stored with the
    weights, set from :mod:`selfmodel.train.chain_init`, not learned by gradient); the axes and
    points are parameters.
    """

    def __init__(self, dof: int, generator: torch.Generator | None = None, net_per_metre: float = 1.0):
        super().__init__()
        self.dof = dof
        a = torch.randn(dof, 3, generator=generator)
        self.axis_raw = nn.Parameter(a / a.norm(dim=-1, keepdim=True))
        self.point = nn.Parameter(0.05 * torch.randn(dof, 3, generator=generator))
        # each joint moves by gain * q + offset: 1 and 0 for a healthy robot (kept fixed in
        # training from scratch); fine-tuning on a changed body learns them (a stuck motor:
        # gain 0, offset its angle; a shifted encoder: an offset)
        self.angle_gain = nn.Parameter(torch.ones(dof))
        self.angle_offset = nn.Parameter(torch.zeros(dof))
        self.register_buffer("parent", torch.arange(dof) - 1)
        self.register_buffer("prismatic", torch.zeros(dof, dtype=torch.bool))
        self.register_buffer("observed", torch.ones(dof, dtype=torch.bool))
        # a prismatic joint's value is in metres; the poses are in network units
        self.register_buffer("net_per_metre", torch.tensor(float(net_per_metre)))
        self._order: tuple[tuple[int, ...], tuple[int, ...]] | None = None
        self._register_load_state_dict_pre_hook(self._fill_defaults)

    def _fill_defaults(self, state_dict, prefix, *args, **kwargs) -> None:
        """Weights saved before gains or trees existed load as a healthy serial revolute chain."""
        state_dict.setdefault(prefix + "angle_gain", torch.ones(self.dof))
        state_dict.setdefault(prefix + "angle_offset", torch.zeros(self.dof))
        state_dict.setdefault(prefix + "parent", torch.arange(self.dof) - 1)
        state_dict.setdefault(prefix + "prismatic", torch.zeros(self.dof, dtype=torch.bool))
        state_dict.setdefault(prefix + "observed", torch.ones(self.dof, dtype=torch.bool))
        state_dict.setdefault(prefix + "net_per_metre", self.net_per_metre.clone())
        self._order = None

    def calibration_parameters(self) -> list[nn.Parameter]:
        return [self.angle_gain, self.angle_offset]

    @torch.no_grad()
    def set_tree(self, parents, prismatic, observed=None) -> None:
        """Set the tree (parent joint of each joint, -1: the base), the joint types and which
        joints were seen to move anything."""
        par = torch.as_tensor(np.asarray(parents, np.int64))
        pri = torch.as_tensor(np.asarray(prismatic, bool))
        self.observed.copy_(torch.as_tensor(np.ones(self.dof, bool) if observed is None else np.asarray(observed, bool)))
        if par.shape != (self.dof,) or pri.shape != (self.dof,):
            raise ValueError(f"a tree of {self.dof} joints needs {self.dof} parents and types")
        self.parent.copy_(par)
        self.prismatic.copy_(pri)
        self._order = None
        self.order()

    def order(self) -> tuple[int, ...]:
        """The joints, each after its parent (checked: the parents must form a tree)."""
        key = tuple(int(x) for x in self.parent.tolist())
        if self._order is None or self._order[0] != key:
            done, order = {-1}, []
            while len(order) < self.dof:
                ready = [j for j in range(self.dof) if j not in done and key[j] in done]
                if not ready:
                    raise ValueError(f"the joints' parents {list(key)} do not form a tree")
                order += ready
                done.update(ready)
            self._order = (key, tuple(order))
        return self._order[1]

    @property
    def axis(self) -> torch.Tensor:
        return self.axis_raw / self.axis_raw.norm(dim=-1, keepdim=True).clamp_min(1e-8)

    def forward(self, q_rad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Part poses for joint values (B, dof) (radians; metres for prismatic joints):
        rotations (B, K, 3, 3) and translations (B, K, 3) mapping part-frame points to the
        world, K = dof + 1 (part 0: identity)."""
        B = q_rad.shape[0]
        q_rad = q_rad * self.angle_gain + self.angle_offset
        a = self.axis.expand(B, -1, -1)
        Rj = axis_angle_matrix(a, q_rad)  # (B, dof, 3, 3)
        p = self.point.expand(B, -1, -1)
        tj = p - (Rj @ p.unsqueeze(-1)).squeeze(-1)  # rotation about the line through p
        if bool(self.prismatic.any()):
            pri = self.prismatic.view(1, -1, 1)
            eye = torch.eye(3, dtype=Rj.dtype, device=Rj.device)
            Rj = torch.where(pri.unsqueeze(-1), eye, Rj)
            tj = torch.where(pri, a * (q_rad * self.net_per_metre).unsqueeze(-1), tj)
        R: list = [None] * (self.dof + 1)
        t: list = [None] * (self.dof + 1)
        R[0] = torch.eye(3, dtype=q_rad.dtype, device=q_rad.device).expand(B, 3, 3)
        t[0] = torch.zeros(B, 3, dtype=q_rad.dtype, device=q_rad.device)
        order = self.order()
        parent = self._order[0]
        for j in order:
            k = parent[j] + 1
            R[j + 1] = R[k] @ Rj[:, j]
            t[j + 1] = (R[k] @ tj[:, j].unsqueeze(-1)).squeeze(-1) + t[k]
        return torch.stack(R, 1), torch.stack(t, 1)


def rotation_6d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from two 3-vectors by Gram-Schmidt (columns e1, e2, e3)."""
    e1 = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - (e1 * b).sum(-1, keepdim=True) * e1
    e2 = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return torch.stack([e1, e2, torch.cross(e1, e2, dim=-1)], -1)


class PoseMLP(nn.Module):
    """Part poses as a function of the joints: (sin q, cos q) -> per part a rotation (6-D
    representation) and a translation. Every part, the base's included, gets its pose from
    the network, initialized so that each part already moves with the joints: a part that
    starts static would absorb the swept volume of moving links (a degenerate "fan")."""

    def __init__(self, dof: int, parts: int, hidden: int, generator: torch.Generator | None = None, init_scale: float = 0.3):
        super().__init__()
        self.parts = parts
        self.net = nn.Sequential(nn.Linear(2 * dof, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, parts * 9))
        with torch.no_grad():
            self.net[-1].weight.mul_(init_scale)
            self.net[-1].bias.zero_()
        self.register_buffer("identity6", torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))

    def forward(self, q_rad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = q_rad.shape[0]
        out = self.net(torch.cat([torch.sin(q_rad), torch.cos(q_rad)], -1)).view(B, self.parts, 9)
        r6 = out[..., :6] + self.identity6
        return rotation_6d(r6[..., :3], r6[..., 3:]), out[..., 6:]


def _quantize(grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Baked grids (K, 1, n, n, n) -> int16 steps of the same shape, each part's lowest value
    (K,) and its step (K,): 65,535 steps between a part's lowest and highest value; a value
    is ``(steps + 32767) * step + low``."""
    flat = grid.reshape(grid.shape[0], -1).float()
    low, high = flat.amin(1), flat.amax(1)
    step = ((high - low) / 65534.0).clamp_min(1e-12)
    steps = torch.round((flat - low[:, None]) / step[:, None]).clamp_(0, 65534) - 32767.0
    return steps.to(torch.int16).reshape(grid.shape), low, step


def _dequantize(steps: torch.Tensor, low: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Values from interpolated steps (any shape) and their part's ``low`` and ``step``
    (broadcast against it): the inverse of :func:`_quantize`."""
    return (steps + 32767.0) * step + low


def _norm3(d: torch.Tensor) -> torch.Tensor:
    """|d| over the last axis of (M, 3) vectors. Without gradients, as a product with ones
    and a root in place (a norm over a last axis of 3 runs several times slower on the CPU);
    with them, ``norm`` (its gradient at 0 is 0, the root's would be infinite)."""
    if torch.is_grad_enabled() and d.requires_grad:
        return d.norm(dim=-1)
    return (d * d).mm(d.new_ones(3, 1)).squeeze(1).sqrt_()


def _trilinear(flat: torch.Tensor, n: int, u: torch.Tensor, offset) -> torch.Tensor:
    """Trilinear interpolation in cubes of n^3 nodes stored one after another in ``flat``
    (depth z, height y, width x, as ``grid_sample`` orders them): points ``u`` (M, 3) in a
    cube's [-1, 1]^3 (x, y, z; the corner nodes at +-1, as ``align_corners``), clamped to the
    cube (``padding_mode="border"``), of the cube that starts at ``offset`` (an int or (M,)).
    Differentiable in ``u``. Eight gathers and seven lerps: for points at random, whose reads
    miss the cache, int16 nodes are half the bytes to miss (on the EPYC host, 128^3 nodes, the
    other core busy: 132 ns a lookup against 256 ns for ``grid_sample`` on float32)."""
    s = ((u + 1.0) * (0.5 * (n - 1))).clamp(0.0, n - 1.0)
    with torch.no_grad():
        i0 = s.floor().clamp_(max=n - 2)
        # the node's index in its cube as one product (exact: float32 holds every integer
        # below 2^24, float64 for larger cubes); column arithmetic on an (M, 3) array is
        # several times slower on the CPU
        i = i0 if n**3 <= 2**24 else i0.double()
        base = i.mm(torch.tensor([[1.0], [n], [n * n]], dtype=i.dtype, device=i.device)).squeeze(1).to(torch.int64)
        base += offset
    fx, fy, fz = (s - i0).unbind(1)

    def at(o: int) -> torch.Tensor:
        return flat.take(base + o if o else base).float()

    c00 = torch.lerp(at(0), at(1), fx)
    c10 = torch.lerp(at(n), at(n + 1), fx)
    c01 = torch.lerp(at(n * n), at(n * n + 1), fx)
    c11 = torch.lerp(at(n * n + n), at(n * n + n + 1), fx)
    return torch.lerp(torch.lerp(c00, c10, fy), torch.lerp(c01, c11, fy), fz)


class PartShapes(nn.Module):
    """K small SDF networks on Fourier features, evaluated together with batched matmuls.

    Each part is a ball plus a learned residual: ``d_k(x) = |x - c_k| - r_k + mlp_k(x)``. At
    the start (residual ~ 0) the union of the balls is already a signed distance, so every
    point of space is outside the parts it is far from (no part claims all of space), and
    the residual networks only have to learn the shapes near the body. The centres are set
    from the first observation (:meth:`FastSDFNet.init_from_observation`).
    """

    def __init__(self, parts: int, cfg: FastConfig, generator: torch.Generator | None = None):
        super().__init__()
        self.parts, self.cfg = parts, cfg
        d_in = 3 + 6 * cfg.fourier_bands
        dims = [d_in] + [cfg.hidden] * cfg.layers + [1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            bound = math.sqrt(6.0 / a) / math.sqrt(2) * (0.01 if last else 1.0)
            self.weights.append(nn.Parameter((torch.rand(parts, a, b, generator=generator) * 2 - 1) * bound))
            self.biases.append(nn.Parameter(torch.zeros(parts, 1, b)))
        self.bound_center = nn.Parameter(0.3 * torch.randn(parts, 1, 3, generator=generator))
        self.bound_log_radius = nn.Parameter(torch.full((parts, 1), math.log(0.1)))
        # the largest a part's ball may grow (network units): a ball that grows to hold half
        # the robot would send most queries through its network and invite ghost surfaces
        self.register_buffer("max_radius", torch.full((parts, 1), math.inf))
        self._register_load_state_dict_pre_hook(self._fill_max_radius)
        # the residuals tabulated by bake() (not saved with the weights): grids (K, 1, n, n, n),
        # their cubes' centres (K, 3) and half sides (K, 1)
        self.register_buffer("baked_grid", None, persistent=False)
        self.register_buffer("baked_centre", None, persistent=False)
        self.register_buffer("baked_half", None, persistent=False)
        self.register_buffer("baked_error", None, persistent=False)
        # each part's lowest grid value and 16-bit step (K,): the grids are kept on those steps
        self.register_buffer("baked_low", None, persistent=False)
        self.register_buffer("baked_step", None, persistent=False)

    def _fill_max_radius(self, state_dict, prefix, *args, **kwargs) -> None:
        """Weights saved before the cap existed load uncapped."""
        state_dict.setdefault(prefix + "max_radius", torch.full((self.parts, 1), math.inf))

    def radius(self) -> torch.Tensor:
        """(K, 1) the balls' radii, capped at :attr:`max_radius`."""
        return torch.minimum(self.bound_log_radius.exp(), self.max_radius)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """[x, sin(pi 2^l x), cos(pi 2^l x)] for l < L (..., 3) -> (..., 3 + 6 L): every octave's
        sines in one call and its cosines in another (fewer, larger kernels than an octave at a
        time, and no error carried from octave to octave as in a double-angle recurrence)."""
        L = self.cfg.fourier_bands
        a = x.unsqueeze(-2) * (math.pi * 2.0 ** torch.arange(L, dtype=x.dtype, device=x.device)).unsqueeze(-1)
        return torch.cat([x, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], -1)

    @property
    def baked(self) -> bool:
        """True when the residuals are read from the grids of :meth:`bake`."""
        return self.baked_grid is not None

    @torch.no_grad()
    def bake(self, resolution: int, chunk: int = 65536, check_points: int = 20000) -> None:
        """Tabulate every part's residual network on a grid of ``resolution``^3 nodes over the
        cube that holds its ball and the reach around it (the only place it acts); from now on
        the residuals are read from the grids by trilinear interpolation (differentiable in the
        points, as the network is) instead of being computed. Queries get faster; the values
        move from the network's by the interpolation error (measured in the Queries benchmark).
        :attr:`baked_error` (K,) is each part's largest departure from its network at
        ``check_points`` random points where the residual acts. Weights change nothing here
        after a bake: :meth:`unbake` goes back to the networks."""
        if self.cfg.residual_reach <= 0:
            raise ValueError("bake needs residual_reach > 0 (with 0 a part's network acts everywhere)")
        if resolution < 2:
            raise ValueError(f"bake needs at least 2 nodes a side; got {resolution}")
        self.unbake()
        dev = self.bound_center.device
        centre = self.bound_center[:, 0].detach().float()
        half = (self.radius().detach().float() + 2.0 * self.cfg.residual_reach).clamp_max(1e3)
        g = torch.linspace(-1.0, 1.0, resolution, device=dev)
        # nodes in grid_sample's order: depth (z), height (y), width (x)
        unit = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).flip(-1).reshape(-1, 3)
        # only the nodes a lookup can read: within the ball of the reach (where the residual
        # acts) and one cell diagonal beyond it; the cube's corners stay 0 (never read)
        inside = unit.norm(dim=-1) <= 1.0 + 2.0 * math.sqrt(3.0) / (resolution - 1)
        gen = torch.Generator(device=dev).manual_seed(0)
        grids, checks = [], []
        with torch.autocast(dev.type, enabled=False):
            for k in range(self.parts):
                X = centre[k] + half[k] * unit[inside]
                v = torch.zeros(len(unit), device=dev)
                v[inside] = torch.cat([self._mlp(k, X[a : a + chunk]) for a in range(0, len(X), chunk)])
                grids.append(v.reshape(1, resolution, resolution, resolution))
                # random points where the residual acts, to measure how far the lookups depart
                # from the network (network units; what a baked model adds to its error bound)
                u = torch.randn(check_points, 3, generator=gen, device=dev)
                u = u / u.norm(dim=-1, keepdim=True) * torch.rand(check_points, 1, generator=gen, device=dev) ** (1 / 3)
                X = centre[k] + half[k] * u
                checks.append((X, self._mlp(k, X)))
            # kept as 16-bit steps (:func:`_quantize`), in memory as in a saved file: half the
            # bytes of float32, so a lookup's random reads miss the cache half as often, a grid
            # read back from a file is this one exactly, and the departure below covers the rounding
            self.baked_grid, self.baked_low, self.baked_step = _quantize(torch.stack(grids))
            self.baked_centre, self.baked_half = centre, half
            errors = [(self._lookup(k, X) - exact).abs().max() for k, (X, exact) in enumerate(checks)]
        self.baked_error = torch.stack(errors)

    def shape_key(self) -> str:
        """A hash of everything a bake reads (the part networks, balls and caps, the reach):
        the key of a cached bake."""
        import hashlib

        h = hashlib.sha256(repr(self.cfg.residual_reach).encode())
        for t in (*self.weights, *self.biases, self.bound_center, self.bound_log_radius, self.max_radius):
            h.update(t.detach().float().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()

    def baked_state(self) -> dict[str, torch.Tensor]:
        """The grids of :meth:`bake` as tensors to save (:meth:`load_baked` reads them): each
        part's grid as 16-bit steps between its lowest and highest value, as :meth:`bake`
        keeps it (half the bytes of float32)."""
        if self.baked_grid is None:
            raise ValueError("nothing is baked")
        return {"grid_steps": self.baked_grid, "grid_low": self.baked_low, "grid_step": self.baked_step,
                "centre": self.baked_centre, "half": self.baked_half, "error": self.baked_error}

    def load_baked(self, state: dict[str, torch.Tensor]) -> None:
        """Bake from saved grids (:meth:`baked_state`); ValueError when they do not fit the parts."""
        K = self.parts
        steps, low, step = (state.get(k) for k in ("grid_steps", "grid_low", "grid_step"))
        if (steps is None or low is None or step is None or steps.dtype != torch.int16 or steps.ndim != 5
                or tuple(low.shape) != (steps.shape[0],) or tuple(step.shape) != (steps.shape[0],)):
            raise ValueError("the saved grids do not fit this model's parts")
        c, h, e = (state.get(k) for k in ("centre", "half", "error"))
        if (c is None or h is None or e is None or steps.shape[:2] != (K, 1) or len(set(steps.shape[2:])) != 1
                or steps.shape[-1] < 2 or tuple(c.shape) != (K, 3) or tuple(h.shape) != (K, 1) or tuple(e.shape) != (K,)):
            raise ValueError("the saved grids do not fit this model's parts")
        dev = self.bound_center.device
        self.baked_centre, self.baked_half, self.baked_error, self.baked_low, self.baked_step = (
            t.to(device=dev, dtype=torch.float32) for t in (c, h, e, low, step))
        self.baked_grid = steps.to(device=dev).contiguous()

    def unbake(self) -> None:
        """Read the residuals from the networks again."""
        self.baked_grid = self.baked_centre = self.baked_half = self.baked_error = None
        self.baked_low = self.baked_step = None

    def _lookup(self, k: int | None, x: torch.Tensor) -> torch.Tensor:
        """Residuals from the baked grids: part ``k`` at points (M, 3) -> (M,), or every part
        (``k`` None) at its points (K, M, 3) -> (K, M)."""
        n = self.baked_grid.shape[-1]
        flat = self.baked_grid.reshape(-1)
        if k is None:
            K, M = x.shape[0], x.shape[1]
            u = (x.float() - self.baked_centre[:, None]) / self.baked_half[:, None]
            offset = (torch.arange(K, device=x.device) * n**3).repeat_interleave(M)
            steps = _trilinear(flat, n, u.reshape(K * M, 3), offset).reshape(K, M)
            return _dequantize(steps, self.baked_low[:, None], self.baked_step[:, None])
        u = (x.float() - self.baked_centre[k]) / self.baked_half[k]
        steps = _trilinear(flat, n, u, k * n**3)
        return _dequantize(steps, self.baked_low[k], self.baked_step[k])

    def _mlp(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Residual of part ``k`` at its points (M, 3) -> (M,)."""
        if self.baked_grid is not None:
            return self._lookup(k, x)
        h = self.features(x)
        n = len(self.weights)
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            # mm, then the bias in place: addmm first copies the broadcast bias into its output
            # (as long as the product itself for a 64-wide layer)
            h = torch.mm(h, W[k].to(h.dtype)).add_(b[k].to(h.dtype))
            if i < n - 1:
                h = _silu(h)
        return h[:, 0].float()

    def single(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """SDF (M,) of part ``k`` alone at its part-frame points (M, 3) (as :meth:`forward`)."""
        ball = (x - self.bound_center[k]).norm(dim=-1) - self.radius()[k]
        reach = self.cfg.residual_reach
        if reach <= 0:
            return ball + self._mlp(k, x)
        w = _fade(ball, reach)
        idx = (ball < 2.0 * reach).nonzero().squeeze(1)
        if idx.numel() == 0:
            return ball
        return ball.index_add(0, idx, w.index_select(0, idx) * self._mlp(k, x.index_select(0, idx)))

    DENSE_ROWS = 4096
    """At most this many (part, point) pairs are computed densely (all parts at all points)."""

    def _dense_mlp(self, x_part: torch.Tensor) -> torch.Tensor:
        """Every part's residual at its points (K, M, 3) -> (K, M), batched over the parts."""
        if self.baked_grid is not None:
            return self._lookup(None, x_part)
        h = self.features(x_part)
        n = len(self.weights)
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.bmm(h, W.to(h.dtype)).add_(b.to(h.dtype))
            if i < n - 1:
                h = _silu(h)
        return h.squeeze(-1).float()

    def forward(self, x_part: torch.Tensor) -> torch.Tensor:
        """Part-frame points (K, M, 3) -> SDF (K, M) of each part at its own points.

        With ``residual_reach`` > 0, a part's residual acts only near its ball: fully within
        ``reach`` of the ball's surface, fading out (smoothstep) to nothing at ``2 reach``.
        Beyond, the part is its ball and its network is not evaluated at all (the same in
        training and in queries), which makes queries away from the body cheap."""
        ball = (x_part - self.bound_center).norm(dim=-1) - self.radius()
        reach = self.cfg.residual_reach
        if reach <= 0:
            return ball + self._dense_mlp(x_part)
        w = _fade(ball, reach)
        if x_part.shape[0] * x_part.shape[1] <= self.DENSE_ROWS:
            # few points (a touch search, a planner's check): every part's network at every
            # point in one batched pass costs less than the per-part selections; the weight is
            # 0 where a part's residual does not act, so the values and gradients are the same
            return ball + w * self._dense_mlp(x_part)
        out = []
        for k in range(self.parts):
            idx = (ball[k] < 2.0 * reach).nonzero().squeeze(1)
            if idx.numel() == 0:
                out.append(ball[k])
                continue
            res = self._mlp(k, x_part[k].index_select(0, idx))
            out.append(ball[k].index_add(0, idx, w[k].index_select(0, idx) * res))
        return torch.stack(out)

    def posed(self, x_world: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """World points (B, N, 3), part poses (rotations (B, K, 3, 3), translations (B, K, 3))
        -> (B, K, N): every part's SDF at the points, as :meth:`forward` gives it at the points
        brought into each part's frame, ``x_k = R_k^T (x - t_k)``.

        The balls are measured in the world (``|x_k - c_k| = |x - (t_k + R_k c_k)|``: the poses
        are rigid), so only the points within a part's residual reach are brought into its
        frame and through its network; most points of a query far from most parts never are."""
        B, N, _ = x_world.shape
        K = self.parts
        if self.cfg.residual_reach <= 0 or B * N * K <= self.DENSE_ROWS:
            with _exact(x_world):
                x_part = torch.einsum("bkji,bknj->bkni", R, x_world.unsqueeze(1) - t.unsqueeze(2))
            return self(x_part.permute(1, 0, 2, 3).reshape(K, B * N, 3)).reshape(K, B, N).permute(1, 0, 2)
        flat, cand, near, parts = self._sparse(x_world, R, t)
        out = []
        for k, idx, values in parts:
            out.append(flat[k] if idx is None else flat[k].index_copy(0, idx, values))
        return torch.stack(out).reshape(K, B, N).permute(1, 0, 2)

    def union_posed(self, x_world: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The hard union (the minimum over the parts, (B, N)) of :meth:`posed`, without making
        every part's distance at every point: the points near no part's ball take the nearest
        ball's distance, only the others the minimum over the parts' values. The same values as
        ``posed(...).amin(1)``, and the same gradients: the net's forward, in training and in
        queries, with a hard union."""
        B, N, _ = x_world.shape
        if self.cfg.residual_reach <= 0 or B * N * self.parts <= self.DENSE_ROWS:
            return self.posed(x_world, R, t).amin(1)
        flat, cand, near, parts = self._sparse(x_world, R, t)
        sub = flat.index_select(1, cand)  # (K, M): every part at the points near any ball
        rows = []
        for k, idx, values in parts:
            rows.append(sub[k] if idx is None else sub[k].masked_scatter(near[k], values))
        union = flat.amin(0)
        if len(cand):
            union = union.index_copy(0, cand, torch.stack(rows).amin(0))
        return union.reshape(B, N)

    def _ball_distances(self, x_world: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(K, B N): every part's ball distance at world points (B, N, 3), part poses (B, K, 3,
        3), (B, K, 3). |x - c|^2 = |x|^2 + |c|^2 - 2 x.c, one batched product: 4x faster than
        an exact distance per pair, and exact to fp32 rounding away from the centre (the error of
        the square is about 1e-7, so about 2e-7 in the distance at 2 * reach = 0.26; the part's
        value near its ball is measured exactly in :meth:`_sparse`)."""
        B, N, _ = x_world.shape
        c_world = t + torch.einsum("bkij,kj->bki", R, self.bound_center[:, 0].to(R.dtype))  # (B, K, 3)
        # |x|^2 as a product with ones: a sum over a last axis of 3 runs 4x slower on the CPU
        x_sq = (x_world * x_world).reshape(B * N, 3).mm(x_world.new_ones(3, 1)).reshape(B, 1, N)
        sq = x_sq + (c_world * c_world).sum(-1).unsqueeze(2)
        ball = torch.baddbmm(sq, c_world, x_world.transpose(1, 2), alpha=-2.0)
        radius = self.radius().to(ball.dtype)
        # the square is clamped above 0: rounding makes it 0 or below within about 1e-3 of a
        # centre, where the root's gradient would be infinite (0 * inf = NaN in a training step)
        if torch.is_grad_enabled() and (ball.requires_grad or radius.requires_grad):
            ball = ball.clamp_min(_MIN_SQUARE).sqrt() - radius
        else:
            # in place: a query's (B, K, N) arrays are large and each new one costs page faults
            ball = ball.clamp_min_(_MIN_SQUARE).sqrt_().sub_(radius)
        return ball.transpose(0, 1).reshape(self.parts, B * N)

    def _sparse(self, x_world: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
        """The work of :meth:`posed` for many points: every part's ball distance (K, B N), the
        points near any ball (M,), which of those each part's network acts at (K, M), and per
        part ``(k, idx, values)``: its value at the points ``idx`` (of B N) near its ball (None
        where there are none)."""
        B, N, _ = x_world.shape
        K = self.parts
        reach = self.cfg.residual_reach
        with _exact(x_world):
            flat = self._ball_distances(x_world, R, t)
        x_flat = x_world.reshape(B * N, 3)
        radius = self.radius()
        # the points near any part's ball first (one selection over all points), then each
        # part's among those: most points of a query lie far from every part
        with torch.no_grad():
            cand = (flat.amin(0) < 2.0 * reach).nonzero().squeeze(1)
            near = flat.index_select(1, cand) < 2.0 * reach
        parts = []
        for k in range(K):
            idx = cand[near[k]]
            if idx.numel() == 0:
                parts.append((k, None, None))
                continue
            with _exact(x_world):
                xs = x_flat.index_select(0, idx)
                if B == 1:
                    xp = (xs - t[0, k]) @ R[0, k]  # rows: R^T (x - t)
                else:
                    b = torch.div(idx, N, rounding_mode="floor")
                    xp = torch.einsum("mji,mj->mi", R[:, k].index_select(0, b), xs - t[:, k].index_select(0, b))
                # near its ball the part's distance is measured exactly, in its frame
                bs = _norm3(xp - self.bound_center[k].to(xp.dtype)) - radius[k].to(xp.dtype)
            parts.append((k, idx, bs + _fade(bs, reach) * self._mlp(k, xp)))
        return flat, cand, near, parts


class FastSDFNet(nn.Module):
    """sdf(x, q) in network units: (B, N, 3) points, (B, dof) joints in [-1, 1] -> (B, N)."""

    def __init__(self, normalizer: Normalizer, cfg: FastConfig = FastConfig(), seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.cfg = cfg
        self.dof = normalizer.dof
        self.parts = cfg.parts or self.dof + 1
        self.register_buffer("q_lower", torch.tensor(normalizer.q_lower_rad, dtype=torch.float32))
        self.register_buffer("q_upper", torch.tensor(normalizer.q_upper_rad, dtype=torch.float32))
        if cfg.kinematics == "chain":
            if self.parts != self.dof + 1:
                raise ValueError("the 'chain' kinematics has one part per joint plus the base")
            self.chain = ChainKinematics(self.dof, g, normalizer.distance_to_net(1.0))
        elif cfg.kinematics == "mlp":
            torch.manual_seed(seed)
            self.chain = PoseMLP(self.dof, self.parts, cfg.kin_hidden, g)
        else:
            raise ValueError(f"unknown kinematics {cfg.kinematics!r}")
        self.shapes = PartShapes(self.parts, cfg, g)

    def calibration_parameters(self) -> list[nn.Parameter]:
        """The joint-reading corrections the training may learn (the chain's per-joint
        offsets); none with the ``mlp`` kinematics, which has no joints to correct."""
        if isinstance(self.chain, ChainKinematics):
            return list(self.chain.calibration_parameters())
        return []

    def joints_rad(self, q_net: torch.Tensor) -> torch.Tensor:
        """The chain turns by true angles: network units back to radians (the normalizer's map)."""
        return (q_net + 1.0) / 2.0 * (self.q_upper - self.q_lower) + self.q_lower

    def kinematic(self, q_net: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-pose work: part rotations (B, K, 3, 3) and translations (B, K, 3)."""
        return self.chain(self.joints_rad(q_net))

    def kinematic_features(self, q_net: torch.Tensor) -> torch.Tensor:
        """(B, K * 12): every part's pose, flattened (rotation rows, then translation)."""
        R, t = self.kinematic(q_net)
        return torch.cat([R.flatten(-2), t], -1).flatten(1)

    def part_sdf(self, x_net: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) world points, part poses -> (B, K, N) SDF of every part (:meth:`PartShapes.posed`)."""
        return self.shapes.posed(x_net, R, t)

    def combine(self, d_parts: torch.Tensor) -> torch.Tensor:
        k = self.cfg.part_sharpness
        if k > 0:
            return -torch.logsumexp(-k * d_parts, dim=1) / k
        # amin, not min: no indices (20x faster on a query's (1, K, 200k)); at an exact tie
        # the gradient is shared between the parts
        return d_parts.amin(dim=1)

    def forward(self, x_net: torch.Tensor, q_net: torch.Tensor) -> torch.Tensor:
        R, t = self.kinematic(q_net)
        if self.cfg.part_sharpness <= 0:
            return self.shapes.union_posed(x_net, R, t)
        return self.combine(self.part_sdf(x_net, R, t))

    @torch.no_grad()
    def structure(self, joint_names, normalizer: Normalizer):
        """The learned tree as a :class:`selfmodel.model.structure.KinematicStructure` (world
        metres at q = 0). Raises ValueError for the 'mlp' kinematics (it has no joints)."""
        from .structure import structure_from_arrays

        if self.cfg.kinematics != "chain":
            raise ValueError("the 'mlp' kinematics has no joints to describe")
        ch = self.chain
        axes = ch.axis.detach().cpu().double().numpy()
        points = normalizer.points_to_world(ch.point.detach().cpu().double().numpy())
        # any point of a revolute axis is as good; the one nearest the part it moves reads best
        centres = normalizer.points_to_world(self.shapes.bound_center.detach().cpu().double().numpy()[1:, 0])
        points = points + axes * np.sum((centres - points) * axes, 1, keepdims=True)
        pri = ch.prismatic.cpu().numpy()
        points[pri] = centres[pri]  # a slide has no line: its part's centre
        return structure_from_arrays(
            joint_names, ch.parent.cpu().numpy(), ch.prismatic.cpu().numpy(), axes, points, normalizer.q_lower_rad, normalizer.q_upper_rad, ch.observed.cpu().numpy(),
            ch.angle_gain.detach().cpu().double().numpy(), ch.angle_offset.detach().cpu().double().numpy())

    @torch.no_grad()
    def init_from_chain(self, est, normalizer: Normalizer) -> None:
        """Start from a :class:`selfmodel.train.chain_init.ChainEstimate` (world metres): the
        chain's axes and points, and each part's ball at its explained points."""
        if self.cfg.kinematics != "chain":
            raise ValueError("init_from_chain needs the 'chain' kinematics")
        f32 = dict(dtype=torch.float32, device=self.shapes.bound_center.device)
        self.chain.set_tree(est.parents, est.prismatic, est.observed)
        self.chain.axis_raw.copy_(torch.as_tensor(est.axes, **f32))
        self.chain.point.copy_(torch.as_tensor(normalizer.points_to_net(np.asarray(est.points_m)), **f32))
        self._set_balls(np.arange(self.parts), est.part_centres_m, est.part_radii_m, normalizer)

    @torch.no_grad()
    def _set_balls(self, parts: np.ndarray, centres_m, radii_m, normalizer: Normalizer) -> None:
        """Each of ``parts``' ball at a centre (world metres at q = 0) with an RMS radius."""
        f32 = dict(dtype=torch.float32, device=self.shapes.bound_center.device)
        ix = torch.as_tensor(np.asarray(parts, np.int64), device=self.shapes.bound_center.device)
        self.shapes.bound_center[ix] = torch.as_tensor(normalizer.points_to_net(np.asarray(centres_m)), **f32)[:, None]
        radii = np.asarray(radii_m)
        # a part that explains no points (an invisible joint) starts as a 1 mm ball
        r = normalizer.distance_to_net(np.where(radii > 0, np.maximum(radii, 0.01), 0.001))
        self.shapes.bound_log_radius[ix] = torch.log(torch.as_tensor(r, **f32))[:, None]
        # a ball may grow to 1.75 times its estimate, the RMS radius of its points (and at least 2 cm
        # more): the farthest point of a uniform rod lies at 1.73 RMS radii; enough to cover its
        # part, not to swallow its neighbours
        cap = np.maximum(1.75 * r, r + normalizer.distance_to_net(0.02))
        self.shapes.max_radius[ix] = torch.as_tensor(cap, **f32)[:, None]

    @torch.no_grad()
    def add_found_joints(self, found, normalizer: Normalizer) -> None:
        """Joints found after the start (a :class:`selfmodel.train.chain_init.FoundJoints`, from
        :func:`~selfmodel.train.chain_init.find_unobserved_joints`): their place in the tree,
        type, axis and point, and their parts' balls; they count as observed from now on."""
        if self.cfg.kinematics != "chain":
            raise ValueError("add_found_joints needs the 'chain' kinematics")
        if not found.joints:
            return
        j = np.asarray(found.joints, np.int64)
        ch = self.chain
        parents, prismatic, observed = ch.parent.cpu().numpy().copy(), ch.prismatic.cpu().numpy().copy(), ch.observed.cpu().numpy().copy()
        parents[j], prismatic[j], observed[j] = found.parents, found.prismatic, True
        ch.set_tree(parents, prismatic, observed)
        f32 = dict(dtype=torch.float32, device=ch.axis_raw.device)
        ix = torch.as_tensor(j, device=ch.axis_raw.device)
        ch.axis_raw[ix] = torch.as_tensor(found.axes, **f32)
        ch.point[ix] = torch.as_tensor(normalizer.points_to_net(np.asarray(found.points_m)), **f32)
        self._set_balls(j + 1, found.part_centres_m, found.part_radii_m, normalizer)
        # each starts as the largest ball it may be (its cap), which encloses its points: its
        # RMS ball covers only its middle (a finger's ends lie at ~1.7 RMS radii), and a part is
        # trained only where it is the union's minimum, so whatever its start leaves out stays
        # its parent's; the free space around the part then shrinks it to its shape
        ix = torch.as_tensor(j + 1, device=self.shapes.bound_center.device)
        self.shapes.bound_log_radius[ix] = torch.log(self.shapes.max_radius[ix])
        # the part's network was fitted around an empty ball elsewhere: it starts again as its ball
        for k in j + 1:
            self.shapes.weights[-1][k].zero_()
            self.shapes.biases[-1][k].zero_()

    def joint_rows(self, joints) -> list[tuple[nn.Parameter, list[int]]]:
        """The parameters of joints ``joints`` alone, with their rows: each joint's axis and
        point (the chain's rows ``j``) and its part's network, ball and radius (the shapes' rows
        ``j + 1``): what an optimizer restarts when those joints begin to learn."""
        if self.cfg.kinematics != "chain":
            raise ValueError("joint_rows needs the 'chain' kinematics")
        j = [int(x) for x in joints]
        parts = [x + 1 for x in j]
        sh = self.shapes
        return ([(self.chain.axis_raw, j), (self.chain.point, j)]
                + [(p, parts) for p in (*sh.weights, *sh.biases, sh.bound_center, sh.bound_log_radius)])

    def hand_over(self, joints, normalizer: Normalizer, steps: int = 400, points: int = 8192, lr: float = 1e-3,
                  seed: int = 0) -> dict:
        """Make room for parts added after the start (:meth:`add_found_joints`): each one's parent
        was trained with that part's points as its own (a finger smeared over the hand it moves
        on) and, where two parts overlap, the union takes the lower value: the new part, a ball
        around its points, would never be the minimum there, so neither its shape nor its axis
        would learn anything. So the parent gives up the region the new part's ball sweeps over
        its joint's range: its residual network is fitted (``steps`` Adam steps on ``points``
        samples, only that part's weights) to the CSG difference ``max(d_parent, -d_swept)``,
        its values elsewhere kept. The data then decides who owns what again. Returns, per
        joint, the parent part, how much the parent's values moved away from the swept region
        (mean and p99, metres) and the share of points inside the new ball where the new part
        is now the lower one."""
        if self.cfg.kinematics != "chain":
            raise ValueError("hand_over needs the 'chain' kinematics")
        if self.shapes.baked:
            raise ValueError("hand_over fits the part networks: unbake first")
        sh, ch = self.shapes, self.chain
        dev = sh.bound_center.device
        gen = torch.Generator(device=dev).manual_seed(int(seed))
        report = {}
        lo = torch.as_tensor(np.asarray(normalizer.q_lower_rad, np.float64), dtype=torch.float32, device=dev)
        hi = torch.as_tensor(np.asarray(normalizer.q_upper_rad, np.float64), dtype=torch.float32, device=dev)
        reach = float(self.cfg.residual_reach)
        for j in (int(x) for x in joints):
            c, par = j + 1, int(ch.parent[j]) + 1
            with torch.no_grad():
                # the new ball's centre, in the parent's frame, over the joint's range (the other
                # joints at 0: the parent-to-child motion depends on this joint alone)
                q = torch.zeros(64, ch.dof, device=dev)
                q[:, j] = torch.linspace(0.0, 1.0, 64, device=dev) * (hi[j] - lo[j]) + lo[j]
                R, t = ch(q)
                R_rel = R[:, par].transpose(1, 2) @ R[:, c]  # child frame -> parent frame
                t_rel = torch.einsum("nji,nj->ni", R[:, par], t[:, c] - t[:, par])
                centre = sh.bound_center[c, 0]
                path = R_rel @ centre + t_rel  # (64, 3)
                r = sh.radius()[c, 0]

                def swept(x):  # SDF of the union of the balls along the path
                    return torch.cdist(x, path).amin(1) - r

                def sample(n):
                    u = torch.randn(n, 3, generator=gen, device=dev)
                    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=gen, device=dev) ** (1 / 3)
                    return u

                # a quarter around the sweep; the rest over the parent's acting region (to keep its
                # values), two thirds of those near its surface, where its shape is
                n_near = points // 4
                near = path[torch.randint(0, len(path), (n_near,), generator=gen, device=dev)] + 2.0 * r * sample(n_near)
                cand = sh.bound_center[par, 0] + (sh.radius()[par, 0] + 2.0 * reach) * sample(8 * points)
                d_cand = sh.single(par, cand).abs()
                n_surf = (points - n_near) * 2 // 3
                surf = cand[d_cand.argsort()[:n_surf]]
                far = cand[torch.randperm(len(cand), generator=gen, device=dev)[: points - n_near - n_surf]]
                X = torch.cat([near, surf, far])
                before = sh.single(par, X)
                dS = swept(X)
                target = torch.maximum(before, -dS)
                # the points the carve moves, weighed as much as all the others: under a plain
                # mean of |error| they are a few percent of the samples, and an L1 fit leaves a
                # minority where it was (measured on the panda: the hand's values on a finger's
                # path moved by under 2 mm of the 32 the carve asks)
                moved = dS < 0
                w_moved = 0.5 / max(int(moved.sum()), 1)
                w_kept = 0.5 / max(int((~moved).sum()), 1)
                weight = torch.where(moved, torch.full_like(dS, w_moved), torch.full_like(dS, w_kept))
            params = [*sh.weights, *sh.biases]
            keep = [p_.detach().clone() for p_ in params]
            was = [p_.requires_grad for p_ in params]
            for p_ in params:
                p_.requires_grad_(True)
            opt = torch.optim.Adam(params, lr=lr)
            with torch.enable_grad():
                for i in range(int(steps)):
                    for g_ in opt.param_groups:  # cosine decay: the last steps settle the values kept
                        g_["lr"] = lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * i / max(int(steps), 1))))
                    opt.zero_grad(set_to_none=True)
                    ((sh.single(par, X) - target).abs() * weight).sum().backward()
                    opt.step()
            with torch.no_grad():
                for p_, k0, g in zip(params, keep, was):  # only the parent's slice moves
                    mask = torch.zeros(p_.shape[0], *([1] * (p_.ndim - 1)), dtype=torch.bool, device=dev)
                    mask[par] = True
                    p_.copy_(torch.where(mask, p_, k0))
                    p_.requires_grad_(g)
                change = (sh.single(par, X) - before).abs()[dS > 0.5 * r]  # away from the sweep
                x_c = centre + 0.75 * r * sample(1024)  # inside the new ball, at joint values along the range
                i = torch.randint(0, len(path), (1024,), generator=gen, device=dev)
                x_p = torch.einsum("mij,mj->mi", R_rel[i], x_c) + t_rel[i]
                won = (sh.single(c, x_c) < sh.single(par, x_p)).float().mean()
            report[j] = {"parent_part": par,
                         "kept_mean_m": float(normalizer.distance_to_world(change.mean())) if len(change) else 0.0,
                         "kept_p99_m": float(normalizer.distance_to_world(change.quantile(0.99))) if len(change) else 0.0,
                         "new_part_lower": float(won)}
        return report

    @torch.no_grad()
    def init_from_observation(self, cloud_net: torch.Tensor, q_net: torch.Tensor) -> None:
        """Spread the parts' balls over one observed cloud (N, 3) at joints (dof,): centres at
        farthest-point samples of the cloud, brought into each part's frame."""
        idx = [0]
        d = (cloud_net - cloud_net[0]).norm(dim=-1)
        for _ in range(self.parts - 1):
            idx.append(int(d.argmax()))
            d = torch.minimum(d, (cloud_net - cloud_net[idx[-1]]).norm(dim=-1))
        c_world = cloud_net[idx]  # (K, 3)
        R, t = self.kinematic(q_net[None])
        c_part = torch.einsum("kji,kj->ki", R[0], c_world - t[0])
        self.shapes.bound_center.copy_(c_part[:, None, :])
