"""Evaluation of a trained self-model on held-out poses: `selfmodel eval --run RUN`.

For each pose of the split: the belief mesh (coarse-to-fine marching cubes) and its
Chamfer-L1 (Occupancy Networks: mean of accuracy, predicted -> target, and completeness,
target -> predicted, over surface samples) against (a) the observed cloud, as the paper did,
and (b) the true posed mesh; the same for the nearest-neighbour baseline (the observed cloud
of the training pose with the closest joint angles) and the random baseline (a random
training pose's cloud); the SDF error against the exact oracle at points within 1 cm of the
true surface and at 1-5 cm; occupancy IoU over uniform points; time per mesh.

``RUN/eval.json`` keys: ``split``, ``poses`` (indices), ``config``, ``per_pose`` (a list of
rows with the metrics below), and ``summary``: for every metric ``{"mean", "std", "median"}``.
Metrics (metres unless named otherwise): ``chamfer_true``, ``chamfer_obs``,
``nn_chamfer_true``, ``nn_chamfer_obs``, ``random_chamfer_true``, ``random_chamfer_obs``,
``sdf_mae_near`` (|d| < 1 cm), ``sdf_mae_mid`` (1-5 cm), ``iou`` (0-1), ``mesh_seconds``, and
``chamfer_outer`` (``accuracy_outer``, ``completeness_outer``: the same against the true body's
outer surface alone, see below), ``inner_face_share`` (the share of the link meshes' area that
lies inside the body), and
the metrics without a meshing floor (:func:`surface_metrics`): ``surface_abs_sdf`` (mean |belief
SDF| at samples of the true body's outer surface above the floor), ``surface_abs_sdf_p95``,
``surface_far_share`` (share of those samples where |belief SDF| > 5 mm), ``unseen_share`` (share
farther than 1 cm from that pose's observed cloud), ``seen_abs_sdf`` and ``unseen_abs_sdf`` (the
mean |belief SDF| on each part of the split); the same on the *open* surface alone, without the
faces in slots narrower than about 7 mm that no camera looks into (:data:`SLOT_CLEARANCE_M`:
``open_far_share``, ``open_abs_sdf``, ``open_abs_sdf_p95``, ``open_unseen_abs_sdf``; ``slot_share``,
``slot_far_share``); for a model with an error bound
(:func:`bound_metrics`, over the SDF-error points): ``bound_coverage`` (share with |true -
predicted| <= bound), ``bound_mean`` (m), and both for the seen and the unseen surface
(``bound_coverage_seen``, ``bound_mean_unseen``, ...), outside and inside the true body
(``bound_coverage_outside``, ``bound_coverage_inside``, ...), and ``bound_safe_outside`` (the share
of the points outside whose true distance is at least the predicted one less the bound).

**The true surface** is the outer surface of the true body, not every face of its link meshes:
link meshes overlap at the joints (a link's end inside the next one, a turret's faces under
the shoulder), and a face inside another link is no surface of the body: no camera can see it,
and the exact oracle itself is centimetres away from it (on the wx200 13% of the link meshes'
area lies more than 5 mm inside the body). A sample of the posed link meshes is on the outer
surface when the exact SDF there is at least ``-EvalConfig.outer_tol_m`` (the oracle is
accurate to about 0.25 mm on the wx200's outer surface). The surface metrics, the seen/unseen
split and the points of the SDF error and of the bound are drawn from the outer surface
above the floor (:data:`FLOOR_CLEARANCE_M`; before 2026-12-20 the SDF-error and bound points
also came from the base's underside);
``chamfer_true`` keeps every face (comparable with earlier figures), ``chamfer_outer`` does not.

:func:`structure_errors` scores a learned kinematic tree against the true one (joint types,
parents, axis angles, axis-line distances); it is a diagnostic: nothing trains on it.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_write_bytes, atomic_write_json
from ..data import Dataset
from ..errors import SelfModelError
from ..model.structure import KinematicStructure
from ..run import RunFolder
from .learned import LearnedSelfModel
from .meshing import model_mesh
from .open import run_dataset
from .oracle import OracleSelfModel


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate and how finely."""

    split: str = "test"
    """'test', 'val' or 'train'."""
    poses: int | None = None
    """Evaluate only the first N poses of the split (None: all)."""
    resolution: int = 256
    """Marching-cubes samples along the longest side of the bounds."""
    chamfer_samples: int = 100_000
    """Surface samples per mesh for Chamfer-L1."""
    sdf_samples: int = 20_000
    """Points near the true surface for the SDF error."""
    iou_samples: int = 100_000
    """Uniform points in the bounds for occupancy IoU."""
    seed: int = 0
    """Seed of the samples and of the random baseline."""
    outer_tol_m: float = 0.001
    """A sample of the posed link meshes belongs to the true body's outer surface when the exact
    SDF there is at least minus this (metres); deeper samples are faces inside the body."""


def chamfer_l1(pred_pts: np.ndarray, target_pts: np.ndarray) -> tuple[float, float, float]:
    """(Chamfer-L1, accuracy, completeness) between two point samples, metres."""
    from scipy.spatial import cKDTree

    acc = float(cKDTree(target_pts).query(pred_pts, workers=-1)[0].mean())
    comp = float(cKDTree(pred_pts).query(target_pts, workers=-1)[0].mean())
    return (acc + comp) / 2.0, acc, comp


FLOOR_CLEARANCE_M = 0.002
"""True-surface samples lower than this lie on the floor (the base's underside): no camera can
see them, and no metric counts them."""

SLOT_PROBE_M = 0.005
SLOT_CLEARANCE_M = 0.002
"""A true-surface sample lies in a *slot* when the exact SDF :data:`SLOT_PROBE_M` out along its
normal is below this: another face lies within about 7 mm in front of it (the faces between two
links that meet at a joint, a turret's underside over the base). No camera looks into a slot that
narrow from a metre or more away, in any pose, so no observation can show its faces; the
surface metrics are also reported on the *open* surface alone (``open_*``) beside the whole."""


def slot_surface(oracle, q_rad: np.ndarray, points_m: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Which true-surface samples (N,) lie in a slot (:data:`SLOT_CLEARANCE_M`), from the exact
    oracle and the samples' outward normals (N, 3); a diagnostic split, never seen by a model."""
    p = np.asarray(points_m, float) + SLOT_PROBE_M * np.asarray(normals, float)
    with torch.no_grad():
        c = np.asarray(oracle.sdf(p, q_rad), dtype=np.float64).reshape(-1)
    return c < SLOT_CLEARANCE_M


def outer_surface(oracle, q_rad: np.ndarray, points_m: np.ndarray, tol_m: float = 0.001) -> np.ndarray:
    """Which samples (N,) of the posed link meshes lie on the true body's outer surface (the
    exact SDF there at least ``-tol_m``; see the module docstring), as a bool mask."""
    with torch.no_grad():
        d = np.asarray(oracle.sdf(np.asarray(points_m, float), q_rad), dtype=np.float64).reshape(-1)
    return d >= -float(tol_m)


def _mesh_scores(model, oracle, robot, q, observed_m: np.ndarray, resolution: int, samples: int, seed: int,
                 tol_m: float) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, np.ndarray, object]:
    """``model`` meshed at ``q`` and scored against the true mesh the same way for a belief and
    for the oracle: the mesh time, Chamfer-L1 to every link face and to the outer surface,
    ``inner_face_share`` and :func:`surface_metrics` on the outer surface (its slots marked).
    Samples of the belief's mesh use ``seed``, of the true mesh ``seed + 1``. Returns (row, the
    belief's samples, the true samples, their faces, the outer mask, the posed true mesh)."""
    import trimesh

    t = time.perf_counter()
    mesh = model_mesh(model, q, resolution)
    row = {"mesh_seconds": time.perf_counter() - t}
    pred = np.asarray(trimesh.sample.sample_surface(mesh, samples, seed=seed)[0])
    posed = robot.posed_mesh(q)
    true, tri = trimesh.sample.sample_surface(posed, samples, seed=seed + 1)
    true = np.asarray(true)
    outer = outer_surface(oracle, q, true, tol_m)
    row["chamfer_true"], row["accuracy_true"], row["completeness_true"] = chamfer_l1(pred, true)
    row["chamfer_outer"], row["accuracy_outer"], row["completeness_outer"] = chamfer_l1(pred, true[outer])
    row["inner_face_share"] = float(1.0 - outer.mean())
    slot = slot_surface(oracle, q, true[outer], np.asarray(posed.face_normals[tri[outer]]))
    row.update(surface_metrics(model, q, true[outer], observed_m, slot=slot))
    return row, pred, true, tri, outer, posed


def oracle_reference(ds: Dataset, poses, resolution: int = 256, samples: int = 100_000,
                     tol_m: float = 0.001) -> dict:
    """What the exact oracle itself scores on the metrics :func:`evaluate` reports, on poses of
    ``ds`` (means over the poses, metres): meshed like a belief, its Chamfer-L1 to every link
    face (``chamfer_true``, with accuracy and completeness) and to the outer surface
    (``chamfer_outer``), ``inner_face_share``, and :func:`surface_metrics` (0 up to the oracle's
    own accuracy: the reference beside every model's figure)."""
    oracle = OracleSelfModel(ds.robot)
    rows = []
    for s, i in enumerate(poses):
        pose = ds[int(i)]
        rows.append(_mesh_scores(oracle, oracle, ds.robot, pose.joints_rad, pose.points_m, resolution, samples, 2 * s, tol_m)[0])
    return {"poses": [int(i) for i in poses], "resolution": int(resolution),
            **{k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}}


def sdf_error_points(true_points_m: np.ndarray, normals: np.ndarray, outer: np.ndarray, n: int, rng: np.random.Generator,
                     bounds_min_m, bounds_max_m, reach_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The points (n, 3) at which the SDF error and the bound are scored: samples of the outer
    surface above the floor (``outer`` & z > :data:`FLOOR_CLEARANCE_M`), each moved along its
    normal by a uniform offset within ``reach_m``, clipped to the scene bounds; and which
    surface sample (n,) each came from."""
    base = np.flatnonzero(np.asarray(outer, bool) & (np.asarray(true_points_m)[:, 2] > FLOOR_CLEARANCE_M))
    if len(base) == 0:
        raise SelfModelError("no sample of the true outer surface lies above the floor")
    k = base[rng.integers(0, len(base), n)]
    p = true_points_m[k] + normals[k] * rng.uniform(-reach_m, reach_m, n)[:, None]
    return k, np.clip(p, bounds_min_m, bounds_max_m)


def surface_metrics(model, q_rad: np.ndarray, true_points_m: np.ndarray, observed_m: np.ndarray,
                    far_m: float = 0.005, unseen_m: float = 0.01, slot: np.ndarray | None = None) -> dict:
    """Metrics of a belief at samples of the true surface, with no meshing (and so no meshing
    floor): |belief SDF| there (mean, p95, share above ``far_m``), split into the surface the
    pose's own cloud shows (within ``unseen_m`` of an observed point) and the rest. With ``slot``
    (N,) (:func:`slot_surface`), the same on the open surface alone (``open_*``), the share of
    the samples in slots (``slot_share``) and the far share there (``slot_far_share``)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(true_points_m, float)
    above = pts[:, 2] > FLOOR_CLEARANCE_M
    pts = pts[above]
    with torch.no_grad():
        d = np.abs(np.asarray(model.sdf(pts, q_rad), dtype=np.float64).reshape(-1))
    unseen = cKDTree(observed_m).query(pts, workers=-1)[0] > unseen_m
    nan = float("nan")
    out = {
        "surface_abs_sdf": float(d.mean()),
        "surface_abs_sdf_p95": float(np.percentile(d, 95)),
        "surface_far_share": float((d > far_m).mean()),
        "unseen_share": float(unseen.mean()),
        "seen_abs_sdf": float(d[~unseen].mean()) if (~unseen).any() else nan,
        "unseen_abs_sdf": float(d[unseen].mean()) if unseen.any() else nan,
    }
    if slot is not None:
        sl = np.asarray(slot, bool)[above]
        op = ~sl
        out.update({
            "slot_share": float(sl.mean()),
            "slot_far_share": float((d[sl] > far_m).mean()) if sl.any() else nan,
            "open_abs_sdf": float(d[op].mean()) if op.any() else nan,
            "open_abs_sdf_p95": float(np.percentile(d[op], 95)) if op.any() else nan,
            "open_far_share": float((d[op] > far_m).mean()) if op.any() else nan,
            "open_unseen_abs_sdf": float(d[op & unseen].mean()) if (op & unseen).any() else nan,
        })
    return out


def bound_metrics(err_m: np.ndarray, bound_m: np.ndarray, base_points_m: np.ndarray, observed_m: np.ndarray,
                  unseen_m: float = 0.01, true_sdf_m: np.ndarray | None = None,
                  pred_sdf_m: np.ndarray | None = None) -> dict:
    """How well an error bound holds: the share of points whose true error is within the bound
    (coverage) and the mean bound, over all points and split by whether the true-surface point
    each was drawn from lies within ``unseen_m`` of the pose's observed cloud. With the true and
    predicted SDF: also split into the points outside the true body (``_outside``: what a planner
    asks about) and inside it (``_inside``), and ``bound_safe_outside``: the share of the points
    outside whose true distance is at least ``predicted - bound`` (the clearance a planner with
    the bound assumes; an error the other way only makes it keep farther away)."""
    from scipy.spatial import cKDTree

    unseen = cKDTree(observed_m).query(base_points_m, workers=-1)[0] > unseen_m
    ok = err_m <= bound_m
    out = {"bound_coverage": float(ok.mean()), "bound_mean": float(bound_m.mean())}
    parts = [("seen", ~unseen), ("unseen", unseen)]
    if true_sdf_m is not None:
        parts += [("outside", true_sdf_m > 0), ("inside", true_sdf_m <= 0)]
    for name, m in parts:
        out[f"bound_coverage_{name}"] = float(ok[m].mean()) if m.any() else float("nan")
        out[f"bound_mean_{name}"] = float(bound_m[m].mean()) if m.any() else float("nan")
    if true_sdf_m is not None and pred_sdf_m is not None:
        m = true_sdf_m > 0
        out["bound_safe_outside"] = float((true_sdf_m[m] >= pred_sdf_m[m] - bound_m[m]).mean()) if m.any() else float("nan")
    return out


def _unit_axes(st: KinematicStructure, which: str) -> dict[str, np.ndarray]:
    out = {}
    for s in st.joints:
        a = np.asarray(s.axis, dtype=np.float64)
        n = float(np.linalg.norm(a)) if a.shape == (3,) and np.all(np.isfinite(a)) else 0.0
        if not n > 0:
            raise SelfModelError(f"joint {s.name!r} of the {which} structure has no direction (axis {s.axis})")
        out[s.name] = a / n
    return out


def _parent_names(st: KinematicStructure, which: str) -> dict[str, str | None]:
    names = [s.name for s in st.joints]
    out = {}
    for s in st.joints:
        if isinstance(s.parent, bool) or not isinstance(s.parent, (int, np.integer)) or not -1 <= s.parent < len(names) \
                or s.parent == names.index(s.name):
            raise SelfModelError(f"joint {s.name!r} of the {which} structure has parent {s.parent!r}: expected -1 (the "
                                 f"base) or the index of another of its {len(names)} joints")
        out[s.name] = None if s.parent == -1 else names[s.parent]
    for name in names:  # every joint reaches the base
        up, steps = out[name], 0
        while up is not None and steps <= len(names):
            up, steps = out[up], steps + 1
        if up is not None:
            raise SelfModelError(f"the {which} structure is not a tree: joint {name!r} never reaches the base")
    return out


def structure_errors(learned: KinematicStructure, true: KinematicStructure) -> dict:
    """A learned kinematic tree scored against the true one (e.g. the URDF's,
    :meth:`selfmodel.query.OracleSelfModel.structure`), joint by joint, matched by name (so
    the two may list their joints in different orders).

    Returns ``{"joints": [...], "totals": {...}}``. Per joint, in the true structure's order:
    ``name``; ``kind`` / ``true_kind`` and ``type_right``; ``parent`` / ``true_parent`` (the
    parent joint's NAME, None for the base) and ``parent_right``; ``axis_deg``, the angle
    between the axis lines (sign-free: a flipped axis is 0 deg); ``line_mm``, the distance from
    the true joint's point to the learned axis line in mm when both call the joint revolute
    (None otherwise: a prismatic joint has no line); ``observed``, the learned flag. Totals:
    ``dof``; ``types_right`` and ``parents_right`` (shares of all joints, 0-1); ``axis_deg_max``
    / ``axis_deg_mean`` and ``line_mm_max`` / ``line_mm_mean`` over the joints the learned
    structure marks observed (an unobserved joint's axis is not known, not guessed; None
    when there is none); ``unobserved`` (the names of the others).

    Both must be :class:`~selfmodel.model.structure.KinematicStructure` over the same joint
    names with valid parents; anything else raises :class:`SelfModelError`."""
    for st, which in ((learned, "learned"), (true, "true")):
        if not isinstance(st, KinematicStructure):
            raise SelfModelError(f"the {which} structure must be a KinematicStructure; got {type(st).__name__}")
        names = [s.name for s in st.joints]
        if not names:
            raise SelfModelError(f"the {which} structure has no joints")
        if len(set(names)) != len(names):
            raise SelfModelError(f"the {which} structure names a joint twice: {', '.join(names)}")
    if {s.name for s in learned.joints} != {s.name for s in true.joints}:
        raise SelfModelError(f"the structures are of other joints: learned {', '.join(s.name for s in learned.joints)}; "
                             f"true {', '.join(s.name for s in true.joints)}")
    la, ta = _unit_axes(learned, "learned"), _unit_axes(true, "true")
    lp, tp = _parent_names(learned, "learned"), _parent_names(true, "true")
    lj = {s.name: s for s in learned.joints}
    rows = []
    for t in true.joints:
        s = lj[t.name]
        angle = float(np.degrees(np.arccos(np.clip(abs(float(la[t.name] @ ta[t.name])), 0.0, 1.0))))
        line = None
        if s.kind == "revolute" and t.kind == "revolute":
            v = np.asarray(t.point_m, np.float64) - np.asarray(s.point_m, np.float64)
            line = float(np.linalg.norm(v - la[t.name] * float(v @ la[t.name]))) * 1e3
        rows.append({"name": t.name, "kind": s.kind, "true_kind": t.kind, "type_right": s.kind == t.kind,
                     "parent": lp[t.name], "true_parent": tp[t.name], "parent_right": lp[t.name] == tp[t.name],
                     "axis_deg": angle, "line_mm": line, "observed": bool(s.observed)})
    seen = [r for r in rows if r["observed"]]
    lines = [r["line_mm"] for r in seen if r["line_mm"] is not None]
    totals = {
        "dof": len(rows),
        "types_right": sum(r["type_right"] for r in rows) / len(rows),
        "parents_right": sum(r["parent_right"] for r in rows) / len(rows),
        "axis_deg_max": max((r["axis_deg"] for r in seen), default=None),
        "axis_deg_mean": float(np.mean([r["axis_deg"] for r in seen])) if seen else None,
        "line_mm_max": max(lines, default=None),
        "line_mm_mean": float(np.mean(lines)) if lines else None,
        "unobserved": [r["name"] for r in rows if not r["observed"]],
    }
    return {"joints": rows, "totals": totals}


def check_compatible(model: LearnedSelfModel, ds: Dataset) -> None:
    name = model.robot_spec.name
    if name != ds.robot_spec.name or tuple(model.joint_names) != tuple(ds.joint_names):
        raise SelfModelError(
            f"this model was trained for robot {name!r} ({', '.join(model.joint_names)}); "
            f"the dataset {ds.path} is of {ds.robot_spec.name!r} ({', '.join(ds.joint_names)})"
        )
    if model.normalizer.to_dict() != ds.normalizer.to_dict():
        raise SelfModelError(f"the dataset {ds.path} has other scene bounds or joint limits than this model")


def evaluate(run_dir: str | Path, data: str | Path | None = None, cfg: EvalConfig = EvalConfig(), progress: bool = True,
             device: str = "cpu") -> dict:
    """Evaluate the run's model (computing on ``device``) on ``cfg.split`` of its dataset (``data``:
    that dataset at another place, after a move; another dataset is refused, see
    :meth:`selfmodel.run.RunRecord.dataset_folder`); ``progress``: a bar on stderr. Writes
    RUN/eval.json and eval.md."""
    from tqdm import tqdm

    run_dir = Path(run_dir)
    model = LearnedSelfModel.load(run_dir).to(device)
    ds = run_dataset(model.record, data)
    check_compatible(model, ds)
    if cfg.split not in ("train", "val", "test"):
        raise SelfModelError(f"unknown split {cfg.split!r}; use train, val or test")
    if not (np.isfinite(cfg.outer_tol_m) and cfg.outer_tol_m >= 0):
        raise SelfModelError(f"--outer-tol-m must be a distance >= 0 (metres); got {cfg.outer_tol_m}")
    split = model.record.split
    idx = np.asarray(split[cfg.split], dtype=np.int64)
    idx = idx[idx < len(ds)]
    if cfg.poses is not None:
        idx = idx[: cfg.poses]
    if len(idx) == 0:
        raise SelfModelError(f"the {cfg.split} split of {ds.path} is empty")
    train_idx = np.asarray(split["train"], dtype=np.int64)
    q_train = ds.joints_rad[train_idx]
    robot = ds.robot
    oracle = OracleSelfModel(robot)
    lo, hi = ds.bounds_m
    rng = np.random.default_rng(cfg.seed)
    rows = []
    for i in tqdm(idx, desc="eval", unit="pose", disable=not progress, file=sys.stderr):
        pose = ds[int(i)]
        q = pose.joints_rad
        s = int(rng.integers(1 << 31))
        obs = pose.points_m
        scores, pred_s, true_s, tri, outer, true = _mesh_scores(model, oracle, robot, q, obs, cfg.resolution,
                                                                cfg.chamfer_samples, s, cfg.outer_tol_m)
        nn = int(train_idx[np.argmin(np.linalg.norm(q_train - q, axis=1))])
        rnd = int(train_idx[rng.integers(len(train_idx))])
        nn_pts, rnd_pts = ds[nn].points_m, ds[rnd].points_m
        row = {"pose": int(i), "nn_pose": nn, "random_pose": rnd, **scores}
        row["chamfer_obs"] = chamfer_l1(pred_s, obs)[0]
        row["nn_chamfer_true"] = chamfer_l1(nn_pts, true_s)[0]
        row["nn_chamfer_obs"] = chamfer_l1(nn_pts, obs)[0]
        row["random_chamfer_true"] = chamfer_l1(rnd_pts, true_s)[0]
        row["random_chamfer_obs"] = chamfer_l1(rnd_pts, obs)[0]
        # SDF error against the exact oracle near the true (outer) surface
        k, p = sdf_error_points(true_s, np.asarray(true.face_normals[tri]), outer, cfg.sdf_samples, rng, lo, hi)
        with torch.no_grad():
            d_true = np.asarray(oracle.sdf(p, q))
            if model.has_bound:
                d_model, bound = (np.asarray(a) for a in model.sdf(p, q, return_bound=True))
            else:
                d_model = np.asarray(model.sdf(p, q))
        err = np.abs(d_model - d_true)
        if model.has_bound:
            row.update(bound_metrics(err, bound, true_s[k], obs, true_sdf_m=d_true, pred_sdf_m=d_model))
        near, mid = np.abs(d_true) < 0.01, (np.abs(d_true) >= 0.01) & (np.abs(d_true) < 0.05)
        row["sdf_mae_near"] = float(err[near].mean()) if near.any() else float("nan")
        row["sdf_mae_mid"] = float(err[mid].mean()) if mid.any() else float("nan")
        u = rng.uniform(lo, hi, (cfg.iou_samples, 3))
        with torch.no_grad():
            occ_t = np.asarray(oracle.sdf(u, q)) <= 0
            occ_m = np.asarray(model.sdf(u, q)) <= 0
        union = np.logical_or(occ_t, occ_m).sum()
        row["iou"] = float(np.logical_and(occ_t, occ_m).sum() / union) if union else float("nan")
        rows.append(row)
    metrics = [k for k in rows[0] if k not in ("pose", "nn_pose", "random_pose")]
    summary = {m: _stats([r[m] for r in rows]) for m in metrics}
    result = {"run": str(run_dir), "dataset": str(ds.path), "split": cfg.split, "poses": idx.tolist(),
              "config": asdict(cfg), "per_pose": rows, "summary": summary,
              "preset": model.preset, "train_status": model.record.raw["status"]}
    atomic_write_json(RunFolder(run_dir).eval_json, result)
    atomic_write_bytes(RunFolder(run_dir).eval_md, markdown_table(result).encode())
    return result


def _stats(values: list[float]) -> dict:
    """Mean, std and median over the poses, ignoring NaN (a figure a pose has no sample for, such
    as the far share in slots of a body without slots); NaN when no pose has it."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan")}
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v))}


def markdown_table(result: dict) -> str:
    s = result["summary"]

    def mm(k):
        return f"{s[k]['mean'] * 1e3:.2f} +- {s[k]['std'] * 1e3:.2f}"

    lines = [
        f"Evaluation of `{result['run']}` ({result['preset']}) on {len(result['poses'])} {result['split']} poses",
        "",
        "| Method | Chamfer-L1 to true mesh (mm) | Chamfer-L1 to observed cloud (mm) |",
        "|---|---|---|",
        f"| Self-model | {mm('chamfer_true')} | {mm('chamfer_obs')} |",
        f"| Nearest neighbour (closest training joints) | {mm('nn_chamfer_true')} | {mm('nn_chamfer_obs')} |",
        f"| Random training pose | {mm('random_chamfer_true')} | {mm('random_chamfer_obs')} |",
        "",
        f"SDF error vs the exact oracle: {mm('sdf_mae_near')} mm within 1 cm of the surface, "
        f"{mm('sdf_mae_mid')} mm at 1-5 cm. Occupancy IoU {s['iou']['mean']:.3f}. "
        f"Mesh time {s['mesh_seconds']['mean']:.2f} s per pose.",
        "",
        f"Chamfer-L1 to the true body's outer surface alone: {mm('chamfer_outer')} mm "
        f"({100 * s['inner_face_share']['mean']:.1f}% of the link meshes' area lies inside the body).",
        "",
        f"Without meshing, at samples of the true body's outer surface above the floor: mean |belief SDF| "
        f"{mm('surface_abs_sdf')} mm (p95 {mm('surface_abs_sdf_p95')} mm); "
        f"{100 * s['surface_far_share']['mean']:.1f}% farther than 5 mm from the belief. "
        f"{100 * s['unseen_share']['mean']:.1f}% of that surface is more than 1 cm from the pose's own cloud: "
        f"|belief SDF| {mm('unseen_abs_sdf')} mm there, {mm('seen_abs_sdf')} mm on the seen surface."
        + (f" Without the {100 * s['slot_share']['mean']:.1f}% of it in slots narrower than ~7 mm (between links; no "
           f"camera looks in): {100 * s['open_far_share']['mean']:.1f}% farther than 5 mm, p95 "
           f"{mm('open_abs_sdf_p95')} mm." if "open_far_share" in s else ""),
        "",
    ]
    if "bound_coverage" in s:
        lines += [
            f"Error bound (points within 5 cm of the true surface): |true - predicted| <= bound for "
            f"{100 * s['bound_coverage']['mean']:.1f}% ({100 * s['bound_coverage_seen']['mean']:.1f}% on the seen "
            f"surface, {100 * s['bound_coverage_unseen']['mean']:.1f}% on the unseen); mean bound {mm('bound_mean')} mm "
            f"(seen {mm('bound_mean_seen')}, unseen {mm('bound_mean_unseen')}). Outside the true body "
            f"{100 * s['bound_coverage_outside']['mean']:.1f}% (and the true distance at least the predicted one less "
            f"the bound for {100 * s['bound_safe_outside']['mean']:.1f}%), inside it {100 * s['bound_coverage_inside']['mean']:.1f}%.",
            "",
        ]
    return "\n".join(lines)


__all__ = ["EvalConfig", "bound_metrics", "chamfer_l1", "evaluate", "markdown_table", "oracle_reference", "outer_surface",
           "sdf_error_points", "slot_surface", "structure_errors", "surface_metrics"]
