"""Recover: continue training the self-model on a few observations of the changed body.
The paper's third step (50 new observations, 100 epochs, the test error every 10 epochs).

:func:`adapt` fine-tunes an existing run on the training split of a new dataset (collected
with ``--damage`` in simulation, or recorded after a real change) into a **new** run folder;
the original run is never written to. Training is :func:`selfmodel.train.train` started from
the original weights (``init_from``) with the original run's preset, learning rate and batch
shape; one **epoch** is ``ceil(N / poses_per_step)`` steps for ``N`` training observations.
It runs in chunks of ``report_every`` epochs, each resuming the last (optimizer state kept;
the learning rate of each chunk follows the loop's cosine schedule over the steps done so far,
so it starts at the peak and decays chunk by chunk), and after every chunk the belief is
measured:

- **Chamfer-L1** (metres, :func:`selfmodel.query.evaluate.chamfer_l1`) between the belief mesh
  (coarse-to-fine marching cubes at ``resolution``) and the damaged robot's **true** shape
  (its posed mesh at the actual joints, rebuilt from the damage recorded in the evaluation
  dataset), on held-out evaluation poses; for recordings without ground truth, against the
  observed cloud;
- the same for the model before adaptation, and, as the bar to reach, the original model's
  Chamfer-L1 to the **intact** robot at the same commanded joints;
- the prediction error (mean ``|sdf|`` of the evaluation clouds at their commanded joints, as
  in :mod:`selfmodel.damage.detect`): how well the belief explains what the cameras now see.

Training time is the loop's own clock (``status.seconds``: optimization only); sample
preparation and the evaluations are reported apart. ``RUN2/adapt.json`` keeps the curve; the
folders it names (:data:`ADAPT_PATH_FIELDS`) are stored relative to ``RUN2``, so the runs and
their data can move together (:func:`read_adapt` gives them back as paths of this machine).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_write_json, read_json_object
from ..data import Dataset
from ..data.format import make_split
from ..errors import SelfModelError
from ..query.evaluate import chamfer_l1
from ..query.learned import LearnedSelfModel
from ..query.meshing import model_mesh
from ..robots.damage import damage_of_manifest, damaged_robot
from ..run import RunFolder
from ..train import preset_config, train, train_config_from_dict
from ..train.checkpoint import read_run
from .detect import Observations, prediction_errors

ADAPT_FILE = RunFolder.ADAPT
#: The fields of ``adapt.json`` that name folders: the original run, the adapted run itself,
#: the data adapted on and the evaluation data (stored relative to the adapted run; files
#: written before that hold absolute paths, which still read).
ADAPT_PATH_FIELDS = ("run", "adapted_run", "data", "eval_data")


@dataclass(frozen=True)
class AdaptConfig:
    """How to fine-tune and how to measure it."""

    epochs: int = 100
    """Passes over the new observations (the paper: 100)."""
    report_every: int = 10
    """Epochs between measurements of the belief (the paper: 10)."""
    lr: float | None = None
    """Peak learning rate (None: the original run's)."""
    eval_poses: int = 5
    """Held-out poses of the changed robot measured at each report."""
    resolution: int = 128
    """Marching-cubes resolution of the belief meshes."""
    chamfer_samples: int = 20_000
    """Surface samples per mesh for Chamfer-L1."""
    threads: int = 1
    """torch CPU threads while training."""
    seed: int = 0
    """Seed of the training batches and the surface samples."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the model is trained and its belief measured."""


def steps_per_epoch(n_train: int, poses_per_step: int) -> int:
    return max(1, math.ceil(n_train / max(1, poses_per_step)))


def poses_for_train_count(n_train: int, seed: int = 0) -> int:
    """The fewest poses a collection with ``seed`` needs for exactly ``n_train`` training poses
    (the split is 18 / 1 / 1 per block of 20)."""
    n = max(1, int(n_train))
    while len(make_split(n, seed)["train"]) < n_train:
        n += 1
    return n


# ----------------------------------------------------------------------------------------
def check_data_for_model(record: dict, ds, what: str = "the dataset") -> None:
    """``ds`` must be of the run's robot, joints and scene bounds (its normalizer)."""
    name = record.get("robot", {}).get("name")
    joints = tuple(record.get("joint_names") or record.get("robot", {}).get("active_joints", ()))
    if name != ds.robot_spec.name or joints != tuple(ds.joint_names):
        raise SelfModelError(
            f"{what} {ds.path} is of robot {ds.robot_spec.name!r} ({', '.join(ds.joint_names)}); "
            f"the model is of {name!r} ({', '.join(joints)})"
        )
    if record.get("normalizer") != ds.normalizer.to_dict():
        raise SelfModelError(
            f"{what} {ds.path} has other scene bounds or joint limits than the model "
            f"(collect damaged robots with --damage: they keep the intact robot's bounds)"
        )


def truth_for(ds):
    """A function q_cmd -> true mesh of the body ``ds`` observed (None for recordings without ground truth)."""
    if ds.manifest.get("source", "sim") != "sim":
        return None, None
    dmg = damaged_robot(ds.robot, damage_of_manifest(ds.manifest))
    return dmg.posed_mesh, dmg


def belief_chamfer(model, qs, targets, resolution: int, samples: int, seed: int) -> list[float]:
    """Chamfer-L1 (metres) of the belief mesh at each commanded pose against a target:
    a trimesh (sampled) or an (M, 3) point array. NaN when the belief has no surface."""
    import trimesh

    out = []
    for k, (q, tgt) in enumerate(zip(qs, targets)):
        try:
            mesh = model_mesh(model, q, resolution)
        except SelfModelError:
            out.append(float("nan"))
            continue
        if len(mesh.faces) == 0:
            out.append(float("nan"))
            continue
        pred = np.asarray(trimesh.sample.sample_surface(mesh, samples, seed=seed + 2 * k)[0])
        if isinstance(tgt, np.ndarray):
            t = tgt
        else:
            t = np.asarray(trimesh.sample.sample_surface(tgt, samples, seed=seed + 2 * k + 1)[0])
        out.append(chamfer_l1(pred, t)[0])
    return out


def _eval_set(eval_ds, n: int):
    """Held-out poses of the evaluation dataset: its test then val split, else its first poses."""
    sp = eval_ds.split
    idx = [int(i) for i in list(sp["test"]) + list(sp["val"])]
    if len(idx) < n:
        idx += [i for i in range(len(eval_ds)) if i not in idx]
    return idx[:n]


def adapt(
    run: str | Path,
    data: str | Path,
    out: str | Path,
    cfg: AdaptConfig = AdaptConfig(),
    *,
    eval_data: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
    log=None,
) -> dict:
    """Fine-tune the run ``run`` on the training split of ``data`` into the new run ``out``.

    ``eval_data``: the dataset whose held-out poses measure the belief (default ``data``'s
    test and val poses). Returns the record written to ``out/adapt.json`` (with absolute paths;
    the file stores them relative to ``out``)."""
    run, out = Path(run), Path(out)
    rec = read_run(run)
    if cfg.epochs < 1 or cfg.report_every < 1:
        raise SelfModelError("--epochs and --report-every must be at least 1")
    if out.resolve() == run.resolve():
        raise SelfModelError(f"--out must be a new run folder: the original run {run} is kept as it is")
    if out.exists() and RunFolder(out).exists() and not overwrite:
        raise SelfModelError(f"a run already exists at {out}; use --overwrite to replace it")
    if out.exists() and not RunFolder(out).exists() and any(out.iterdir()):
        raise SelfModelError(f"output folder exists and is not a selfmodel run: {out}")
    ds = Dataset(data)
    check_data_for_model(rec, ds, "the new dataset")
    n_train = len(ds.split["train"])
    if n_train < 1:
        raise SelfModelError(f"the new dataset {ds.path} has no training poses")
    ev = Dataset(eval_data) if eval_data is not None else ds
    check_data_for_model(rec, ev, "the evaluation dataset")
    eval_idx = _eval_set(ev, cfg.eval_poses)
    qs = ev.joints_rad[eval_idx]
    truth, dmg = truth_for(ev)
    if truth is not None:
        targets = [truth(q) for q in qs]
        intact_targets = [ev.robot.posed_mesh(q) for q in qs]
        target_kind = "true mesh of the changed robot"
    else:
        targets = [ev[i].points_m for i in eval_idx]
        intact_targets = None
        target_kind = "observed cloud"

    say = log or (lambda s: None)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, cfg.threads))
    try:
        before_model = LearnedSelfModel.load(run).to(cfg.device)
        before = belief_chamfer(before_model, qs, targets, cfg.resolution, cfg.chamfer_samples, cfg.seed)
        err0 = _obs_error(before_model, ev, eval_idx)
        intact = (belief_chamfer(before_model, qs, intact_targets, cfg.resolution, cfg.chamfer_samples, cfg.seed)
                  if intact_targets is not None else None)
        del before_model
        base = _train_config_of(rec)
        pps = base.poses_per_step
        spe = steps_per_epoch(n_train, pps)
        lr = cfg.lr if cfg.lr is not None else base.lr
        curve = [{"epoch": 0, "step": 0, "train_seconds": 0.0, "chamfer_m": before, "chamfer_mean_m": _nanmean(before),
                  "prediction_error_m": err0}]
        say(f"adapt: {n_train} new observations, {spe} steps an epoch, {cfg.epochs} epochs; "
            f"Chamfer-L1 to the {target_kind} before: {_nanmean(before) * 1e3:.2f} mm"
            + (f" (intact model on the intact robot: {_nanmean(intact) * 1e3:.2f} mm)" if intact is not None else ""))
        t_wall = time.perf_counter()
        epochs_done = 0
        first = True
        while epochs_done < cfg.epochs:
            epochs_done = min(cfg.epochs, epochs_done + cfg.report_every)
            tcfg = replace(base, steps=epochs_done * spe, lr=lr, seed=cfg.seed, threads=max(1, cfg.threads),
                           val_every_s=1e9, checkpoint_every_s=1e9, device=cfg.device)
            train(ds.path, out, tcfg, resume=not first, overwrite=overwrite and first, progress=progress, init_from=run)
            first = False
            st = read_run(out)["status"]
            m = LearnedSelfModel.load(out).to(cfg.device)
            c = belief_chamfer(m, qs, targets, cfg.resolution, cfg.chamfer_samples, cfg.seed)
            curve.append({"epoch": epochs_done, "step": int(st["step"]), "train_seconds": float(st["seconds"]),
                          "chamfer_m": c, "chamfer_mean_m": _nanmean(c), "prediction_error_m": _obs_error(m, ev, eval_idx)})
            say(f"adapt: epoch {epochs_done:4d}  step {st['step']:5d}  training {st['seconds']:6.1f} s  "
                f"Chamfer-L1 {_nanmean(c) * 1e3:.2f} mm  prediction error {curve[-1]['prediction_error_m'] * 1e3:.2f} mm")
        wall = time.perf_counter() - t_wall
    finally:
        torch.set_num_threads(old_threads)
    result = {
        "run": str(run.resolve()),
        "adapted_run": str(out.resolve()),
        "data": str(ds.path.resolve()),
        "eval_data": str(ev.path.resolve()),
        "eval_poses": eval_idx,
        "damage": ev.manifest.get("damage", {"kind": "intact"}),
        "observations": n_train,
        "epochs": cfg.epochs,
        "steps_per_epoch": spe,
        "lr": lr,
        "target": target_kind,
        "config": asdict(cfg),
        "before_m": _nanmean(before),
        "after_m": curve[-1]["chamfer_mean_m"],
        "intact_m": _nanmean(intact) if intact is not None else None,
        "train_seconds": curve[-1]["train_seconds"],
        "wall_seconds": wall,
        "curve": curve,
    }
    if dmg is not None:
        dmg.close()
    folder = RunFolder(out)
    atomic_write_json(folder.adapt, {**result, **{k: folder.relative_path(result[k]) for k in ADAPT_PATH_FIELDS}})
    return result


def _obs_error(model, ds, idx) -> float:
    """Mean prediction error (mean |sdf| of the observed points at the commanded joints) on poses ``idx``."""
    return float(np.mean(prediction_errors(model, Observations.from_dataset(ds, idx))))


def _train_config_of(rec: dict):
    """The original run's training settings (batch shape, loss, samples, lr, the fast preset's
    switches), as far as this version's :class:`selfmodel.train.TrainConfig` knows them (either
    layout of run.json: :func:`selfmodel.train.train_config_from_dict`); the budget, seed,
    threads, device and validation are this call's, and the chain estimate, camera registration
    and evidence settings this version's defaults."""
    base = preset_config(rec["preset"])
    try:
        old = train_config_from_dict(rec.get("train_config") or {})
    except SelfModelError:
        return base
    own = ("preset", "minutes", "steps", "threads", "device", "seed", "val_every_s", "checkpoint_every_s", "val_poses")
    return replace(old, **{k: getattr(base, k) for k in own},
                   fast=replace(old.fast, **{k: getattr(base.fast, k) for k in ("chain_init", "registration", "evidence")}))


def _nanmean(x) -> float:
    a = np.asarray(x, float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")


def text(result: dict) -> str:
    """The recovery curve as a person reads it."""
    lines = [
        f"adapted {result['run']} -> {result['adapted_run']} on {result['observations']} new observations "
        f"({result['epochs']} epochs of {result['steps_per_epoch']} steps, {result['train_seconds']:.1f} s of training)",
        f"Chamfer-L1 to the {result['target']} on {len(result['eval_poses'])} held-out poses: "
        f"before {result['before_m'] * 1e3:.2f} mm, after {result['after_m'] * 1e3:.2f} mm"
        + (f"; the intact model on the intact robot: {result['intact_m'] * 1e3:.2f} mm "
           f"(after / intact = {result['after_m'] / result['intact_m']:.2f})" if result.get("intact_m") else ""),
        "",
        "epoch  step  training (s)  Chamfer-L1 (mm)  prediction error (mm)",
    ]
    for c in result["curve"]:
        lines.append(f"{c['epoch']:5d}  {c['step']:4d}  {c['train_seconds']:12.1f}  {c['chamfer_mean_m'] * 1e3:15.2f}  "
                     f"{c['prediction_error_m'] * 1e3:21.2f}")
    return "\n".join(lines)


def read_adapt(run_dir: str | Path) -> dict:
    """The ``adapt.json`` of the adapted run ``run_dir``, its folders (:data:`ADAPT_PATH_FIELDS`)
    as absolute paths taken from where ``run_dir`` is now (absolute ones, of older files, as
    they are)."""
    folder = RunFolder(run_dir)
    rec = read_json_object(folder.adapt)
    for k in ADAPT_PATH_FIELDS:
        if isinstance(rec.get(k), str) and rec[k]:
            rec[k] = str(folder.resolve_path(rec[k]))
    return rec


__all__ = ["ADAPT_FILE", "ADAPT_PATH_FIELDS", "AdaptConfig", "adapt", "belief_chamfer", "check_data_for_model",
           "poses_for_train_count", "read_adapt", "steps_per_epoch", "text"]
