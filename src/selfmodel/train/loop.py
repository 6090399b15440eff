"""Training: `selfmodel train --data DIR --out RUN [--preset fast|paper] [--minutes M] [--resume]`.

Both presets learn only from the dataset's joint angles and observed clouds (points with
normals); the ground truth stored beside them is never read here.

- ``fast``: :class:`selfmodel.model.fast.FastSDFNet`, regressed (truncated L1, no second
  derivatives) on signed distances to the observed surface (:mod:`selfmodel.train.samples`),
  precomputed once per pose.
- ``paper``: the published network and SIREN SDF loss (:mod:`selfmodel.model.paper`):
  on-surface points from the cloud with their normals, as many off-surface points uniform in
  the normalized cube.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ..data import Dataset
from ..data.format import MANIFEST
from ..errors import SelfModelError
from ..normalizer import Normalizer
from ..run import RunFolder
from .checkpoint import (
    RUN_FORMAT,
    RUN_VERSION,
    append_metrics,
    CHECKPOINT,
    load_tensors_with_metadata,
    optimizer_tensors,
    read_run,
    restore_optimizer,
    save_tensors,
    write_run,
)
from .chain_init import ChainInitConfig
from .distributed import Distributed
from .calibration import CameraCalibration
from .registration import RegistrationConfig, start_calibration
from .evidence import EvidenceConfig, build_evidence, calibrate, normal_quantile, systematic_sigma, usable_samples
from .samples import KIND_BOUND, SampleConfig, free_margin, pose_samples


@dataclass(frozen=True)
class FastTrainConfig:
    """Settings of the fast preset alone (``TrainConfig.fast``; flags ``--fast.*``)."""

    truncation_m: float = 0.05
    """Targets farther than this from the surface only ask the prediction to be at least
    this far, on the right side (a hinge); nearer ones are regressed (L1)."""
    bf16: bool = True
    """bfloat16 autocast for the part networks (AMX on recent CPUs)."""
    samples: SampleConfig = field(default_factory=SampleConfig)
    """Where training points are drawn."""
    calibrate_joints: bool = False
    """Also learn each joint's gain and offset (always on when fine-tuning from another
    run, where a stuck motor or a shifted encoder shows up as gain 0 or an offset)."""
    calibration_lr_scale: float = 20.0
    """Learning-rate multiplier of the joint gains and offsets."""
    max_poses: int = 3000
    """Training targets are precomputed (before the budget starts) for at most this many
    training poses, a seeded subset of the split; 0: all of them."""
    chain_init: ChainInitConfig = field(default_factory=ChainInitConfig)
    """With 'chain' kinematics: how the kinematic chain is estimated before training."""
    rediscover_at: float = 0.3
    """With 'chain' kinematics: after this fraction of the budget (time, or steps), the joints
    the chain estimate reported unobserved are looked for again in the frames of the model
    being trained, whose axes are far finer by then (:mod:`selfmodel.train.rediscover`; its
    time counts in the budget); 0: never."""
    calibrate_cameras: bool = True
    """Learn each camera's extrinsic error jointly with the body (when the dataset knows
    which camera saw each point; see :mod:`selfmodel.train.calibration`)."""
    camera_lr_scale: float = 0.05
    """Learning-rate multiplier of the camera corrections."""
    refine_registered_cameras: bool = False
    """After a successful camera registration, keep learning the corrections with the body.
    Off by default: measured on noisy wx200 data, the registration leaves 0.1-0.2 mm of each
    camera's displacement, and joint learning drifted back to 4-7 mm (a part's shape absorbs an
    offset on the sides only one camera sees)."""
    registered_targets: bool = True
    """After a successful camera registration (and without refining it), make every training
    target from the clouds moved by it, so that the cameras agree before any distance is
    computed (False: targets in the cameras' nominal frame, the correction applied only to
    the query points, as before). Measured in BENCHMARKS.md, Noise."""
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    """With camera calibration: the cameras registered to each other from the clouds
    before training, where the learned corrections start (see :mod:`selfmodel.train.registration`)."""
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    """Where the body was seen, and the calibrated error bound made from it after
    training (see :mod:`selfmodel.train.evidence`)."""


@dataclass(frozen=True)
class TrainConfig:
    """How to train (a preset fills these; flags override them)."""

    preset: Literal["fast", "paper"] = "fast"
    """Model and loss: 'fast' (ours) or 'paper' (the published network and loss)."""
    minutes: float = 15.0
    """Wall-clock budget of the optimization, minutes (sample preparation not counted)."""
    steps: int | None = None
    """Stop after this many steps instead (deterministic for a seed); None: the time budget."""
    lr: float = 2e-3
    """Peak learning rate (Adam; cosine decay to 5% over the budget)."""
    poses_per_step: int = 8
    """Poses in a batch."""
    points_per_pose: int = 2048
    """Training points per pose in a batch."""
    seed: int = 0
    """Seed of the initialization, the batches and the training samples."""
    val_poses: int = 8
    """Validation poses evaluated at every validation."""
    val_every_s: float = 60.0
    """Seconds between validations (and metric rows)."""
    checkpoint_every_s: float = 60.0
    """Seconds between checkpoints: a kill loses at most this much."""
    threads: int = 0
    """torch CPU threads (0: the cores that other processes leave idle, measured at the start;
    more threads than free cores would make every step wait for the slowest one)."""
    snapshot_every_s: float = 0.0
    """Keep a copy of the weights every this many seconds of training in RUN/snapshots/
    (weights-<seconds>s.safetensors), for learning curves; 0: none."""
    device: str = "cpu"
    """'cpu' or 'cuda' (when present)."""
    fast: FastTrainConfig = field(default_factory=FastTrainConfig)
    """Settings of the fast preset alone (the paper preset trains without them)."""


PRESETS: dict[str, TrainConfig] = {
    "fast": TrainConfig(),
    "paper": TrainConfig(preset="paper", lr=5e-5, poses_per_step=32, points_per_pose=4800),
}


# ----------------------------------------------------------------------------------------
def free_cores(window_s: float = 0.25) -> int:
    """How many of this process's cores other processes leave idle (at least 1): the idle share
    of the CPU time over a short window (``/proc/stat``), times the cores we may run on.
    Without ``/proc/stat`` (not Linux), all of them."""
    import os

    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        n = os.cpu_count() or 1

    def sample() -> tuple[int, int]:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[3] + (v[4] if len(v) > 4 else 0), sum(v)

    try:
        i0, t0 = sample()
        time.sleep(window_s)
        i1, t1 = sample()
    except (OSError, ValueError, IndexError):
        return n
    cpus = os.cpu_count() or n
    idle_cores = (i1 - i0) / max(t1 - t0, 1) * cpus
    return max(1, min(n, int(idle_cores + 0.5)))


def dataset_fingerprint(ds: Dataset) -> dict:
    import hashlib

    h = hashlib.sha256((ds.path / MANIFEST).read_bytes()).hexdigest()
    return {"manifest_sha256": h, "poses": len(ds), "robot": ds.robot_spec.name, "dof": ds.dof}


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise SelfModelError("--device cuda was asked for but no CUDA device is available")
    try:
        return torch.device(name)
    except RuntimeError as e:
        raise SelfModelError(f"unknown device {name!r}: {e}") from None


def rig_cameras(ds: Dataset) -> tuple:
    """The nominal cameras of the dataset's rig (empty when the dataset names none)."""
    from ..collect.rig import RigConfig

    rig = ds.manifest.get("rig")
    if not isinstance(rig, dict) or not rig.get("cameras"):
        return ()
    try:
        return tuple(RigConfig.from_dict(rig).cameras)
    except (SelfModelError, TypeError, KeyError, ValueError):
        return ()


def _depth_noise(ds: Dataset, idx: np.ndarray, cfg: SampleConfig) -> float | None:
    """How noisy the depth is (m): the median over a few of the poses ``idx`` of the largest
    along-ray offset :func:`~.samples.denoise_along_rays` finds; None where the targets need no
    estimate or the clouds carry no cameras."""
    cameras = rig_cameras(ds)
    if not ((cfg.denoise or cfg.free_margin_m is None) and cameras and ds.has_camera_ids and len(idx)):
        return None
    from .samples import denoise_along_rays

    Ts = np.stack([c.T_world_camera() for c in cameras])
    few = idx[np.unique(np.linspace(0, len(idx) - 1, min(6, len(idx))).astype(int))]
    P, C = ds.gather("points_m", few), ds.gather("camera", few)
    return float(np.median([denoise_along_rays(P[k], C[k], Ts, cfg.denoise_k, cfg.denoise_clip)[2].max()
                            for k in range(len(few))]))


class _FastData:
    """Training points, targets, their kinds and cameras of every train pose, in network
    units, computed once."""

    def __init__(self, ds: Dataset, idx: np.ndarray, norm: Normalizer, cfg: SampleConfig, seed: int, progress: bool,
                 corrections=None, noise_m: "float | None | str" = "estimate"):
        """``corrections``: the cameras' estimated calibration errors (rotation vectors (C, 3)
        rad, translations (C, 3) m, pivot (3,) m; see :func:`~.samples.corrected_cloud`): the
        targets are made from the corrected clouds (so that the cameras agree where they see
        the same surface before any target is computed), and the samples carry camera -1 (no
        correction is applied to them again). ``noise_m``: the depth noise the targets are made
        for (:func:`_depth_noise`; None: unknown); ``"estimate"`` measures it on ``idx``.
        Validation and calibration poses take the training data's, so that their targets are
        made the same way as the ones the model learned from."""
        from tqdm import tqdm

        S = cfg.surface + cfg.near + cfg.uniform
        self.x = np.empty((len(idx), S, 3), np.float32)
        self.t = np.empty((len(idx), S), np.float32)
        self.kind = np.empty((len(idx), S), np.int8)
        self.cam = np.empty((len(idx), S), np.int8)
        self.q = norm.joints_to_net(ds.joints_rad[idx]).astype(np.float32)
        cameras = rig_cameras(ds)
        has_ids = bool(cameras) and ds.has_camera_ids
        lo, hi = ds.bounds_m
        self.noise_m = _depth_noise(ds, idx, cfg) if isinstance(noise_m, str) else noise_m
        if (cfg.denoise or cfg.free_margin_m is None) and has_ids and self.noise_m is not None:
            if self.noise_m < cfg.denoise_min_noise_m:  # a clean cloud: no fits
                cfg = replace(cfg, denoise=False, fit_normals=False)
        # the free-space margin, tied to that noise (a fixed one where it is unknown)
        cfg = replace(cfg, free_margin_m=free_margin(cfg, self.noise_m))
        self.free_margin_m = cfg.free_margin_m
        self.denoised = bool(cfg.denoise and has_ids)
        self.corrections = corrections if has_ids else None
        chunk = 64
        bar = tqdm(total=len(idx), desc="targets", unit="pose", disable=not progress, file=sys.stderr, mininterval=0.5)
        for s in range(0, len(idx), chunk):
            sel = idx[s : s + chunk]
            P = ds.gather("points_m", sel)
            N = ds.gather("normals", sel)
            C = ds.gather("camera", sel) if has_ids else None
            for k, i in enumerate(sel):
                rng = np.random.default_rng(np.random.SeedSequence([seed, 7, int(i)]))
                x, t, kind, cam = pose_samples(P[k], N[k], lo, hi, cfg, rng, cameras, None if C is None else C[k],
                                               self.corrections)
                self.x[s + k] = norm.points_to_net(x)
                self.t[s + k] = norm.distance_to_net(t)
                self.kind[s + k] = kind
                self.cam[s + k] = -1 if self.corrected else cam
            bar.update(len(sel))
        bar.close()

    @property
    def corrected(self) -> bool:
        """Whether the targets were made from the cameras' corrected clouds."""
        return self.corrections is not None

    def batch(self, rng: np.random.Generator, B: int, M: int):
        p = rng.integers(0, len(self.x), B)
        j = rng.integers(0, self.x.shape[1], (B, M))
        return (torch.from_numpy(self.x[p[:, None], j]), torch.from_numpy(self.t[p[:, None], j]),
                torch.from_numpy(self.q[p]), torch.from_numpy(self.kind[p[:, None], j]),
                torch.from_numpy(self.cam[p[:, None], j]))


class _Fit(torch.nn.Module):
    """What the optimizer steps: the body model, and the camera corrections when learned."""

    def __init__(self, net: torch.nn.Module, calib: CameraCalibration | None):
        super().__init__()
        self.net, self.calib = net, calib

    @property
    def cfg(self):
        """The body model's config (the paper loss reads its weights there)."""
        return self.net.cfg

    def forward(self, x: torch.Tensor, q: torch.Tensor, cam: torch.Tensor | None = None) -> torch.Tensor:
        if self.calib is not None and cam is not None:
            x = self.calib(x, cam)
        return self.net(x, q)


class _PaperData:
    """On-surface points with normals from the clouds; off-surface points are drawn per step."""

    def __init__(self, ds: Dataset, idx: np.ndarray, norm: Normalizer):
        self.ds, self.idx, self.norm = ds, idx, norm
        self.q = norm.joints_to_net(ds.joints_rad[idx]).astype(np.float32)

    def batch(self, rng: np.random.Generator, B: int, M: int):
        p = np.sort(rng.integers(0, len(self.idx), B))
        P = self.ds.gather("points_m", self.idx[p], dtype=np.float32)
        N = self.ds.gather("normals", self.idx[p], dtype=np.float32)
        j = rng.integers(0, P.shape[1], (B, M))
        x_on = self.norm.points_to_net(np.take_along_axis(P, j[..., None], 1))
        n_on = np.take_along_axis(N, j[..., None], 1)
        x_off = rng.uniform(-1, 1, (B, M, 3)).astype(np.float32)
        return (torch.from_numpy(x_on.astype(np.float32)), torch.from_numpy(n_on), torch.from_numpy(x_off),
                torch.from_numpy(self.q[p]))


# ----------------------------------------------------------------------------------------
def train(
    data: str | Path,
    out: str | Path,
    cfg: TrainConfig = PRESETS["fast"],
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    init_from: Path | None = None,
) -> Path:
    """Train a self-model on a dataset into the run folder ``out``; returns ``out``.

    ``init_from``: another run folder whose weights (and model config) start the training
    instead of a fresh initialization (fine-tuning; see :mod:`selfmodel.damage.recover`).

    Under ``torchrun`` (``WORLD_SIZE`` > 1) it trains data-parallel; see
    :mod:`selfmodel.train.distributed`."""
    if not 0.0 <= cfg.fast.rediscover_at <= 1.0:
        raise SelfModelError(f"--fast.rediscover-at must be a fraction of the budget in [0, 1] (0: never); got {cfg.fast.rediscover_at}")
    ds = Dataset(data)
    out = Path(out)
    dev = _device(cfg.device)
    dist = Distributed.from_env(dev)
    before = _entries(out)
    try:
        return _train(ds, out, dev, dist, cfg, resume, overwrite, progress and dist.lead, init_from)
    except BaseException:
        if dist.lead and not resume and not (out / CHECKPOINT).exists():
            _remove_created(out, before)  # a failure before the first checkpoint must not block a retry
        raise
    finally:
        dist.close()


def _entries(out: Path) -> tuple[Path, set[str] | None]:
    """What exists before a call: the highest missing folder on the way to ``out`` (``out``
    itself when only it is missing; None when ``out`` exists) and the names in ``out``."""
    if out.exists():
        return out, {p.name for p in out.iterdir()} if out.is_dir() else set()
    top = out
    while not top.parent.exists() and top.parent != top:
        top = top.parent
    return top, None


def _remove_created(out: Path, before: tuple[Path, set[str] | None]) -> None:
    """Remove what this call created: the folders it made, or the entries new in ``out``."""
    top, names = before
    if names is None:
        shutil.rmtree(top, ignore_errors=True)
        return
    for p in out.iterdir() if out.is_dir() else ():
        if p.name in names:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _train(ds, out: Path, dev, dist: "Distributed", cfg: TrainConfig, resume: bool, overwrite: bool, progress: bool,
           init_from) -> Path:
    from tqdm import tqdm

    from ..model.registry import build_model, model_config_for

    threads = cfg.threads or free_cores()
    torch.set_num_threads(threads)
    norm = ds.normalizer
    split = {k: v.tolist() for k, v in ds.split.items()}
    if not split["train"]:
        raise SelfModelError(f"dataset {ds.path} has no training poses")
    record = {
        "format": RUN_FORMAT,
        "version": RUN_VERSION,
        "preset": cfg.preset,
        "model_config": model_config_for(cfg.preset),
        "train_config": json.loads(json.dumps(asdict(cfg))),
        "normalizer": norm.to_dict(),
        "robot": ds.manifest["robot"],
        "joint_names": list(ds.joint_names),
        "dataset": {**RunFolder(out).dataset_location(ds.path), **dataset_fingerprint(ds)},
        "split": split,
        "status": {"step": 0, "seconds": 0.0, "done": False},
    }
    if init_from is not None:
        init_rec = read_run(Path(init_from))
        if init_rec["preset"] != cfg.preset or init_rec["normalizer"] != record["normalizer"]:
            raise SelfModelError(f"cannot start from {init_from}: another preset, or other scene bounds or joint limits than {ds.path}")
        record["model_config"], record["init_from"] = init_rec["model_config"], RunFolder(out).relative_path(init_from)
    replace_old = False
    if out.exists() and RunFolder(out).exists():
        if resume:
            old = read_run(out)
            for k in ("preset", "model_config", "normalizer", "dataset", "split"):
                if old.get(k) != record[k] and not (k == "dataset" and old[k].get("manifest_sha256") == record[k]["manifest_sha256"]):
                    raise SelfModelError(f"cannot resume {out}: it was trained with a different {k}")
            record["status"] = old["status"]
            if "chain_init" in old:
                record["chain_init"] = old["chain_init"]
            if "camera_registration" in old:
                record["camera_registration"] = old["camera_registration"]
            if "rediscovery" in old:
                record["rediscovery"] = old["rediscovery"]
        elif not overwrite:
            raise SelfModelError(f"a run already exists at {out}; use --resume to continue it or --overwrite to replace it")
        else:
            replace_old = True  # removed once the new run is ready to be written (below)
    elif out.exists() and any(out.iterdir()):
        raise SelfModelError(f"output folder exists and is not a selfmodel run: {out}")
    elif resume:
        raise SelfModelError(f"nothing to resume: {out} holds no run")
    elif dist.lead:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SelfModelError(f"cannot create run folder {out}: {e.strerror or e}") from None
    dist.barrier()

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.preset, norm, record["model_config"], seed=cfg.seed).to(dev)
    calib = model.calibration_parameters()
    if calib and init_from is None and not cfg.fast.calibrate_joints:
        for p_ in calib:  # trust the joint encoders when learning from scratch
            p_.requires_grad_(False)
    calib_ids = {id(p_) for p_ in calib}
    groups = [{"params": [p_ for p_ in model.parameters() if id(p_) not in calib_ids], "lr_scale": 1.0}]
    if calib:
        groups.append({"params": calib, "lr_scale": cfg.fast.calibration_lr_scale})
    calib_cams = None
    if cfg.preset == "fast" and cfg.fast.calibrate_cameras and ds.has_camera_ids:
        cams = rig_cameras(ds)
        if len(cams) > 1:
            lo_b, hi_b = ds.bounds_m
            calib_cams = CameraCalibration(len(cams), norm.points_to_net((np.asarray(lo_b) + np.asarray(hi_b)) / 2)).to(dev)
            groups.append({"params": list(calib_cams.parameters()), "lr_scale": cfg.fast.camera_lr_scale})
            if cfg.fast.registration.enabled and not (resume and (out / CHECKPOINT).exists()):
                # a resume loads the corrections from the checkpoint; a fresh start (seeded) begins
                # where the cameras' clouds agree
                record["camera_registration"] = start_calibration(
                    calib_cams, ds, np.asarray(split["train"]), norm, cfg.fast.registration, seed=cfg.seed)
            reg = record.get("camera_registration")
            if reg and "skipped" not in reg and not cfg.fast.refine_registered_cameras:
                groups[-1]["lr_scale"] = 0.0  # the registration holds; the body does not move the cameras
                for p_ in calib_cams.parameters():
                    p_.requires_grad_(False)
                if cfg.fast.registered_targets:  # ... and the targets are made in its frame (below)
                    record["targets"] = {"frame": REGISTERED_FRAME}
    fit = _Fit(model, calib_cams)
    opt = torch.optim.Adam(groups, lr=cfg.lr)
    step, spent = int(record["status"]["step"]), float(record["status"]["seconds"])
    if resume and (out / CHECKPOINT).exists():
        tensors, meta = load_tensors_with_metadata(out / CHECKPOINT)
        try:
            model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
            if calib_cams is not None:
                calib_cams.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("calib.")})
            restore_optimizer(opt, {k[6:]: v for k, v in tensors.items() if k.startswith("optim.")},
                              json.loads(meta["optimizer"]))
            step, spent = int(meta["step"]), float(meta["seconds"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise SelfModelError(f"cannot resume {out}: its checkpoint is damaged ({str(e).splitlines()[0]})") from None
    elif init_from is not None:
        from .checkpoint import load_tensors

        try:
            model.load_state_dict(load_tensors(RunFolder(init_from).weights))
        except RuntimeError as e:
            raise SelfModelError(f"weights in {init_from} do not fit the {cfg.preset} model: {str(e).splitlines()[0]}") from None
    elif cfg.preset == "fast" and record["model_config"].get("kinematics") == "chain":
        from .chain_init import estimate_chain_from_dataset

        t_chain = time.perf_counter()
        est = estimate_chain_from_dataset(ds, np.asarray(split["train"]), cfg.fast.chain_init, seed=cfg.seed)
        model.init_from_chain(est, norm)
        record["chain_init"] = {**est.to_dict(), "seconds": round(time.perf_counter() - t_chain, 2)}
    elif cfg.preset == "fast":
        first = int(split["train"][0])
        model.init_from_observation(
            torch.as_tensor(norm.points_to_net(ds[first].points_m), dtype=torch.float32, device=dev),
            torch.as_tensor(norm.joints_to_net(ds[first].joints_rad), dtype=torch.float32, device=dev),
        )
    stepper = dist.wrap(fit)

    train_idx = np.asarray(split["train"])
    val_idx = np.asarray(split["val"][: cfg.val_poses] or split["train"][: cfg.val_poses])
    t_prep = time.perf_counter()
    if cfg.preset == "fast":
        all_fit = _fit_indices(train_idx, cfg)
        fit_idx = all_fit[dist.rank :: dist.world]
        noise_m = _depth_noise(ds, all_fit, cfg.fast.samples)  # every rank the same
        if record.get("targets", {}).get("frame") == REGISTERED_FRAME:
            record["camera_calibration"] = calib_cams.to_record(
                norm.distance_to_world(1.0), norm.points_to_world(calib_cams.pivot.detach().cpu().numpy()))
        corr = _registered_corrections(record)
        data_tr = _FastData(ds, fit_idx, norm, cfg.fast.samples, cfg.seed, progress, corr, noise_m)
        data_va = _FastData(ds, val_idx, norm, cfg.fast.samples, cfg.seed + 1, False, corr, noise_m)
        if data_tr.noise_m is not None:  # what the targets were made from (see SampleConfig.denoise)
            record["depth_noise"] = {"estimated_m": round(data_tr.noise_m, 6), "denoised": data_tr.denoised,
                                     "free_margin_m": round(data_tr.free_margin_m, 6)}
    else:
        data_tr = _PaperData(ds, train_idx[dist.rank :: dist.world], norm)
        data_va = _PaperData(ds, val_idx, norm)
    prep_s = (time.perf_counter() - t_prep + float(record.get("chain_init", {}).get("seconds", 0.0))
              + float(record.get("camera_registration", {}).get("seconds", 0.0)))
    if dist.lead:
        if replace_old:
            # the run and everything derived from its old weights (EE heads, evaluations, task
            # results, figures): --overwrite replaces the run as a whole, but only now that the
            # new one has its start (a failure in the preparation leaves the old run as it was)
            files, folders = RunFolder(out).owned()
            for f in files:
                f.unlink(missing_ok=True)
            for d in folders:
                if d.is_dir():
                    shutil.rmtree(d)
        write_run(out, record)
    dist.barrier()

    budget_s = cfg.minutes * 60.0
    total_steps = cfg.steps
    bar = tqdm(total=total_steps if total_steps else int(budget_s), initial=step if total_steps else int(spent),
               unit="step" if total_steps else "s", desc=f"train {cfg.preset}", disable=not progress,
               file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
    last_ckpt = last_val = time.perf_counter()
    t_start, spent0, step0 = time.perf_counter(), spent, step
    loss_ema = None
    next_snapshot = (math.floor(spent / cfg.snapshot_every_s) + 1) * cfg.snapshot_every_s if cfg.snapshot_every_s else math.inf

    def save():
        # one file holds everything a resume needs, so a kill at any moment leaves a
        # consistent checkpoint; weights.safetensors is the model alone, for users
        ot, info = optimizer_tensors(opt)
        state = model.state_dict()
        tensors = {**{f"model.{k}": v for k, v in state.items()}, **{f"optim.{k}": v for k, v in ot.items()}}
        if calib_cams is not None:
            tensors.update({f"calib.{k}": v for k, v in calib_cams.state_dict().items()})
            record["camera_calibration"] = calib_cams.to_record(
                norm.distance_to_world(1.0), norm.points_to_world(calib_cams.pivot.detach().cpu().numpy()))
        save_tensors(out / CHECKPOINT, tensors, {"step": str(step), "seconds": repr(spent), "optimizer": json.dumps(info)})
        save_tensors(RunFolder(out).weights, state)
        record["status"] = {"step": step, "seconds": spent, "done": False, "prep_seconds": prep_s}
        write_run(out, record)

    rediscover_pending = (cfg.preset == "fast" and record["model_config"].get("kinematics") == "chain" and init_from is None
                          and cfg.fast.rediscover_at > 0 and "rediscovery" not in record)
    try:
        while True:
            spent = spent0 + (time.perf_counter() - t_start)
            stop = step >= total_steps if total_steps is not None else spent >= budget_s
            stop, spent = dist.agree(stop, spent)
            if stop:
                break
            frac = step / total_steps if total_steps else spent / budget_s
            if rediscover_pending and frac >= cfg.fast.rediscover_at:
                rediscover_pending = False
                record["rediscovery"] = _rediscover(model, ds, train_idx, norm, cfg, frac)
                if record["rediscovery"].get("joints"):
                    rows = model.joint_rows(record["rediscovery"]["joints"])
                    grads = _gradients(stepper, [p_ for p_, _ in rows], data_tr, _rng_restart(cfg.seed, step), cfg, norm, dev)
                    record["rediscovery"]["restarted_moments"] = _restart_moments(opt, rows, grads)
                if dist.lead:
                    save()
                    last_ckpt = time.perf_counter()
            for g in opt.param_groups:
                g["lr"] = g.get("lr_scale", 1.0) * cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 11, step] + ([dist.rank] if dist.world > 1 else [])))
            loss = _step(stepper, opt, data_tr, rng, cfg, norm, dev)
            step += 1
            loss_ema = loss if loss_ema is None else 0.98 * loss_ema + 0.02 * loss
            now = time.perf_counter()
            if total_steps:
                bar.update(1)
            else:
                bar.n = int(min(spent, budget_s))
                bar.refresh() if step % 20 == 0 else None
            if step % 20 == 0:
                rate = (step - step0) / max(now - t_start, 1e-9)
                bar.set_postfix(loss=f"{loss_ema:.4g}", steps_s=f"{rate:.1f}", refresh=False)
            if not dist.lead:
                continue
            if now - last_val >= cfg.val_every_s:
                v = validate(model, data_va, cfg, norm, dev)
                append_metrics(out, {"step": step, "seconds": round(spent, 1), "loss": loss_ema, **v})
                last_val = now
            if cfg.snapshot_every_s and spent >= next_snapshot:
                RunFolder(out).snapshots.mkdir(exist_ok=True)
                save_tensors(RunFolder(out).snapshot(spent), model.state_dict())
                next_snapshot += cfg.snapshot_every_s
            if now - last_ckpt >= cfg.checkpoint_every_s:
                save()
                last_ckpt = now
    finally:
        bar.close()
    spent = spent0 + (time.perf_counter() - t_start)
    if dist.lead:
        v = validate(model, data_va, cfg, norm, dev)
        append_metrics(out, {"step": step, "seconds": round(spent, 1), "loss": loss_ema, **v, "final": True})
        save()
        if cfg.preset == "fast" and cfg.fast.evidence.enabled:
            t_ev = time.perf_counter()
            record["bound"] = _make_evidence(model, calib_cams, data_tr, ds, split, norm, cfg, out)
            record["bound"]["seconds"] = round(time.perf_counter() - t_ev, 2)
        record["status"] = {"step": step, "seconds": spent, "done": True, "prep_seconds": prep_s, "processes": dist.world,
                            "threads": threads}
        write_run(out, record)
    dist.barrier()
    return out


def _rediscover(model, ds: Dataset, train_idx: np.ndarray, norm: Normalizer, cfg: TrainConfig, frac: float) -> dict:
    """:func:`.rediscover.rediscover` during training, as run.json's ``rediscovery`` record (a
    failure of the search is recorded, and training goes on with the tree as it was)."""
    from .rediscover import rediscover

    t0 = time.perf_counter()
    rec: dict = {"at_fraction": round(float(frac), 4)}
    try:
        out = rediscover(model, ds, train_idx, norm, cfg.fast.chain_init, cfg.seed)
    except SelfModelError as e:
        rec["error"] = str(e)
        out = None
    if out is not None:
        found, handed = out
        rec.update(found.to_dict())
        rec["names"] = [ds.joint_names[j] for j in found.joints]
        rec["hand_over"] = {ds.joint_names[j]: {k: round(v, 6) if isinstance(v, float) else v for k, v in r.items()}
                            for j, r in handed.items()}
    rec["seconds"] = round(time.perf_counter() - t0, 2)
    return rec


def _gradients(model, params: list, data, rng, cfg: TrainConfig, norm: Normalizer, dev) -> dict:
    """The training loss's gradient on one batch, for ``params`` (id -> tensor); nothing is
    stepped and every gradient is cleared again."""
    model.train()
    x, t, q, kind, cam = (a.to(dev) for a in data.batch(rng, cfg.poses_per_step, cfg.points_per_pose))
    for p_ in model.parameters():
        p_.grad = None
    _fast_loss(model, x, t, q, cfg, norm, kind, cam).backward()
    out = {id(p_): p_.grad.detach().clone() for p_ in params if p_.grad is not None}
    for p_ in model.parameters():
        p_.grad = None
    return out


def _rng_restart(seed: int, step: int) -> np.random.Generator:
    """The batch that measures the restarted rows' gradients (seeded by the run's seed and
    the step; not the training's own stream)."""
    return np.random.default_rng(np.random.SeedSequence([seed, 41, step]))


def _restart_moments(opt: torch.optim.Optimizer, rows, grads: dict | None = None) -> int:
    """Adam's moments of the rows ``rows`` ((parameter, row indices) pairs) as for rows that
    start to learn now: the first moment 0, the second the square of the row's own gradient
    (``grads``: parameter id -> a gradient of the loss, :func:`_gradients`) or, for a
    parameter without one, the mean of the other rows'. Adam corrects its moments' start-up
    bias by the steps of the whole tensor, so rows that got no gradient for most of them (a part
    found partway through training) would otherwise step 3-6 times the learning rate for
    hundreds of steps (m / sqrt(v) with both built from few gradients): the panda's second
    finger, found at 30% of the budget, had its residual thrown 5 cm outward within 90 s and
    never was the union's minimum again. The other rows' mean is no measure of a row whose
    gradients are of another size: a slide's axis moves its part by at most the slide's
    travel (4 cm on the panda), and its gradient was 1,000 times smaller than the revolute axes',
    so with their second moment the fingers' axes stood still (5.3 and 7.6 deg off for the
    last 6 minutes of one run). Returns the number of rows restarted."""
    n = 0
    grads = grads or {}
    for p_, idx in rows:
        st = opt.state.get(p_)
        if not st or "exp_avg" not in st or not idx:
            continue
        own = grads.get(id(p_))
        others = [i for i in range(p_.shape[0]) if i not in set(idx)]
        if own is None and not others:
            continue
        with torch.no_grad():
            typical = st["exp_avg_sq"][others].mean(0) if others else None
            for i in idx:
                st["exp_avg"][i].zero_()
                st["exp_avg_sq"][i].copy_(own[i] * own[i] if own is not None else typical)
                n += 1
    return n


REGISTERED_FRAME = "registered cameras"
"""run.json ``targets.frame`` of a run whose targets were made from the registered clouds."""


def _registered_corrections(record: dict):
    """The corrections a run's targets were made with (see :func:`_corrections`), or None when
    its targets are in the cameras' nominal frame."""
    if record.get("targets", {}).get("frame") != REGISTERED_FRAME or not record.get("camera_calibration"):
        return None
    return _corrections(record["camera_calibration"])


def _corrections(camera_calibration: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cameras' corrections as :func:`~.samples.corrected_cloud` takes them, from run.json's
    ``camera_calibration`` (per camera: rotation vector, translation, the common pivot)."""
    w = np.array([c["rotation_rad"] for c in camera_calibration], np.float64)
    t = np.array([c["translation_m"] for c in camera_calibration], np.float64)
    return w, t, np.asarray(camera_calibration[0]["pivot_m"], np.float64)


def _fit_indices(train_idx: np.ndarray, cfg: TrainConfig) -> np.ndarray:
    """The training poses whose targets are precomputed: a seeded subset of at most
    ``cfg.fast.max_poses`` (fast preset), in pose order."""
    n = cfg.fast.max_poses
    if n and len(train_idx) > n:
        pick = np.random.default_rng(np.random.SeedSequence([cfg.seed, 29])).choice(len(train_idx), n, replace=False)
        return train_idx[np.sort(pick)]
    return train_idx


@torch.no_grad()
def _make_evidence(model, calib, data_tr: "_FastData", ds: Dataset, split: dict, norm: Normalizer, cfg: TrainConfig,
                   out: Path) -> dict:
    """Evidence grids from the training poses' cloud points (corrected for the cameras), the
    bound calibrated on validation poses; written to the run folder (``RunFolder.evidence``)."""
    ec = cfg.fast.evidence
    model.eval()
    S = cfg.fast.samples.surface
    pick = np.random.default_rng(np.random.SeedSequence([cfg.seed, 41])).permutation(len(data_tr.x))[: ec.poses]
    x = torch.from_numpy(data_tr.x[pick, :S])
    if calib is not None:
        x = calib(x, torch.from_numpy(data_tr.cam[pick, :S]))
    grids, lows = build_evidence(model, x.numpy(), data_tr.q[pick], ec)
    val = np.asarray(split["val"][: ec.calibration_poses] or split["train"][: ec.calibration_poses])
    dv = _FastData(ds, val, norm, cfg.fast.samples, cfg.seed + 3, False, data_tr.corrections, data_tr.noise_m)
    xv = torch.from_numpy(dv.x)
    if calib is not None:
        xv = calib(xv, torch.from_numpy(dv.cam))
    usable, depth_bounds = usable_samples(dv.t, dv.kind == KIND_BOUND, ec)
    lo_b, hi_b = ds.bounds_m
    sigma_m = systematic_sigma(ec, ds.manifest.get("rig"), (np.asarray(lo_b) + np.asarray(hi_b)) / 2)
    systematic = norm.distance_to_net(normal_quantile(ec.coverage) * sigma_m)
    # with the cameras known (some samples only bounded), inside targets were exact only to the
    # unseen band: deeper, the bound grows with the depth (see selfmodel.train.evidence)
    inside_band = norm.distance_to_net(cfg.fast.samples.unseen_band_m) if (data_tr.kind == KIND_BOUND).any() else math.inf
    ev, info = calibrate(model, grids, lows, ec, xv.numpy(), dv.t, dv.q, usable, systematic, inside_band, depth_bounds)
    save_tensors(RunFolder(out).evidence, ev.state())
    return {**info, "poses": int(len(pick)), "calibration_poses": int(len(val)), "units": "network",
            "systematic_sigma_m": sigma_m}


def rebuild_evidence(run_dir: str | Path, evidence: EvidenceConfig | None = None, data: str | Path | None = None) -> dict:
    """Make a finished fast run's evidence and error bound again (``evidence``: other settings
    than those it was trained with), from its weights, its camera corrections and the same
    training and validation poses; returns the record's new ``bound`` entry."""
    from ..model.registry import build_model
    from .checkpoint import load_tensors

    run = RunFolder(run_dir)
    raw = run.read_dict()
    if raw.get("preset") != "fast":
        raise SelfModelError(f"{run.path} is a {raw.get('preset')} run: only fast runs have an error bound")
    ds = Dataset(data) if data is not None else Dataset(run.read().dataset_folder(None))
    cfg = train_config_from_dict(raw["train_config"])
    if evidence is not None:
        cfg = replace(cfg, fast=replace(cfg.fast, evidence=evidence))
    norm = Normalizer.from_dict(raw["normalizer"])
    model = build_model("fast", norm, raw["model_config"])
    model.load_state_dict(load_tensors(run.weights))
    calib = None
    if "camera_calibration" in raw and run.checkpoint.exists():
        tensors = load_tensors(run.checkpoint)
        c = {k[6:]: v for k, v in tensors.items() if k.startswith("calib.")}
        if c:
            calib = CameraCalibration(c["rot"].shape[0])
            calib.load_state_dict(c)
    split = raw["split"]
    data_tr = _FastData(ds, _fit_indices(np.asarray(split["train"]), cfg), norm, cfg.fast.samples, cfg.seed, False,
                        _registered_corrections(raw))
    t0 = time.perf_counter()
    bound = _make_evidence(model, calib, data_tr, ds, split, norm, cfg, run.path)
    bound["seconds"] = round(time.perf_counter() - t0, 2)
    raw["bound"] = bound
    stored = raw["train_config"]  # its evidence settings, where its layout keeps them (see train_config_from_dict)
    (stored["fast"] if isinstance(stored.get("fast"), dict) else stored)["evidence"] = asdict(cfg.fast.evidence)
    write_run(run.path, raw)
    return bound


def _fast_loss(model, x, t, q, cfg: TrainConfig, norm: Normalizer, kind=None, cam=None):
    tau = norm.distance_to_net(cfg.fast.truncation_m)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.fast.bf16 and x.device.type == "cpu"):
        pred = model(x, q, cam).float()
    far = t.abs() >= tau
    # near the surface: L1 to the target; far away: only "at least tau, on the right side";
    # where no camera saw: only "between the surface and the nearest observed point", on the
    # side its normal says (pred in [min(0, t), max(0, t)])
    near_loss = (pred - t).abs()
    far_loss = torch.relu(tau - pred * torch.sign(t))
    loss = torch.where(far, far_loss, near_loss)
    if kind is not None:
        interval = torch.relu(pred - torch.clamp_min(t, 0)) + torch.relu(torch.clamp_max(t, 0) - pred)
        loss = torch.where(kind == KIND_BOUND, interval, loss)
    return loss.mean()


def _step(model, opt, data, rng, cfg: TrainConfig, norm: Normalizer, dev) -> float:
    model.train()
    if cfg.preset == "fast":
        x, t, q, kind, cam = (a.to(dev) for a in data.batch(rng, cfg.poses_per_step, cfg.points_per_pose))
        loss = _fast_loss(model, x, t, q, cfg, norm, kind, cam)
    else:
        from ..model.paper import paper_sdf_loss

        x_on, n_on, x_off, q = (a.to(dev) for a in data.batch(rng, cfg.poses_per_step, cfg.points_per_pose))
        loss, _ = paper_sdf_loss(model, x_on, n_on, q, x_off)
    value = float(loss.detach())
    if not math.isfinite(value):  # before the update: the weights in memory and on disk stay the last good ones
        raise SelfModelError(f"training stopped: the loss became {value}; the weights of the last checkpoint, if any, "
                             "are kept (try a lower learning rate, or check the data with `selfmodel info --verify`)")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return value


def validate(model, data, cfg: TrainConfig, norm: Normalizer, dev) -> dict:
    """Error against the observed surface on validation poses (metres): the mean |SDF| at
    observed points, and for 'fast' the mean |error| of the targets within 1 cm."""
    model.eval()
    rng = np.random.default_rng(0)
    out = {}
    with torch.no_grad():
        if cfg.preset == "fast":
            x, t, q, kind, _ = (a.to(dev) for a in data.batch(rng, len(data.x), 4096))
            pred = model(x, q)
            surf = t == 0
            near = (t.abs() < norm.distance_to_net(0.01)) & ~surf & (kind != KIND_BOUND)
            out["val_surface_abs_m"] = float(norm.distance_to_world(pred[surf].abs().mean()))
            out["val_near_err_m"] = float(norm.distance_to_world((pred - t)[near].abs().mean()))
        else:
            x_on, _, _, q = (a.to(dev) for a in data.batch(rng, len(data.q), 4096))
            out["val_surface_abs_m"] = float(norm.distance_to_world(model(x_on, q).abs().mean()))
    return out


def preset_config(name: str, **overrides) -> TrainConfig:
    """The preset ``name`` with ``overrides`` of :class:`TrainConfig` fields (None: the preset's
    value). A nested setting takes a dataclass, or a dict of the fields to change in the
    preset's: ``preset_config("fast", minutes=5, fast={"max_poses": 100, "samples": {"surface": 512}})``."""
    if name not in PRESETS:
        raise SelfModelError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return _merged(PRESETS[name], {k: v for k, v in overrides.items() if v is not None}, strict=True)


def train_config_from_dict(d: dict) -> TrainConfig:
    """The :class:`TrainConfig` of a run.json ``train_config`` (written by ``asdict``): the
    current layout, with the fast preset's settings under ``fast``, or the earlier flat one,
    with them at the top level. Settings the record lacks are its preset's; keys this version
    does not know are ignored; JSON lists become tuples."""
    if not isinstance(d, dict):
        raise SelfModelError(f"a run's train_config must be a JSON object; got {type(d).__name__}")
    d = dict(d)
    nested = d.get("fast")
    fast = dict(nested) if isinstance(nested, dict) else {}
    for k in _FAST_FIELDS:  # the flat layout (before FastTrainConfig)
        if k in d:
            fast.setdefault(k, d.pop(k))
    d["fast"] = fast
    base = PRESETS.get(d.get("preset"), PRESETS["fast"])
    try:
        return _merged(base, d, strict=False)
    except (TypeError, ValueError) as e:
        raise SelfModelError(f"a run's train_config cannot be read: {e}") from None


_FAST_FIELDS = frozenset(f.name for f in fields(FastTrainConfig))


def _merged(base, changes: dict, strict: bool, where: str = ""):
    """``base`` (a dataclass) with ``changes``: a dict given for a nested dataclass changes the
    fields it names in ``base``'s; lists become tuples. ``strict``: an unknown name is an error
    (else it is ignored)."""
    names = {f.name for f in fields(base)}
    unknown = sorted(set(changes) - names)
    if unknown and strict:
        hint = " (the fast preset's settings are under fast=...)" if not where and set(unknown) & _FAST_FIELDS else ""
        raise SelfModelError(f"unknown training setting {where}{unknown[0]}{hint}; "
                             f"{type(base).__name__} has: {', '.join(sorted(names))}")
    kw = {}
    for k in names & set(changes):
        v, cur = changes[k], getattr(base, k)
        if isinstance(v, dict) and is_dataclass(cur):
            v = _merged(cur, v, strict, f"{where}{k}.")
        kw[k] = _tuples(v)
    return replace(base, **kw)


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v
