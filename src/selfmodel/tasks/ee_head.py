"""The end-effector head: two layers on a self-model's frozen kinematic features (the paper's E).

The paper trains two SIREN layers 128 -> 64 -> 3 on the frozen output of its kinematic
branch K (L1 loss) to regress the end-effector point of the training poses, and compares it
with the same network (K + head) trained from random init on the same poses (0.5 cm vs 1.3 cm).

* ``paper`` preset: exactly that; the head is ``SineLayer(128, 64, w0=30)`` then a linear
  layer 64 -> 3 (SIREN-initialized; a sine on the output would bound it).
* ``fast`` preset: its kinematic features are the poses of its learned rigid parts (12 numbers
  a part, :meth:`FastSDFNet.kinematic_features`), for which a sine layer of w0 = 30 is the wrong
  tool; the closest equivalent head is ``Linear(12 K, 64) -> SiLU -> Linear(64, 3)``. Its
  scratch baseline is the fast model's pose network (:class:`PoseMLP` / chain) + that head; a
  chain keeps the run's tree (which joint carries which, which slide: found from the data
  before training, not learned by gradient) and starts its axes and points at random.

The end effector is the robot's ``ee_link`` (with its offset; :class:`~selfmodel.robots.RobotSpec`),
on a branched robot the tip of one branch: the A1's is its right front toe, which only that
leg's three joints move (the other legs' parts still count for touch-EE's body term).

Targets and outputs are in network units (``Normalizer.points_to_net``); predictions come back
in world metres. The EE point of each pose is the dataset's ``ee_m`` (ground truth of the
simulator; the recordings of a real robot carry it from its own FK, as the paper's did).
Training uses the run's own split (run.json), full-batch Adam with a cosine decay.

Files in the run folder (atomic writes): ``ee_head.safetensors`` (the head) and
``ee_scratch.safetensors`` (the scratch network: ``net.*`` its kinematic branch, ``head.*``);
their safetensors metadata hold the settings and the test errors; ``ee_head.json`` collects
the reports of both.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from .._io import atomic_write_json
from ..data import Dataset
from ..errors import SelfModelError
from ..model.registry import build_model
from ..model.siren import SineLayer, siren_init_
from ..query.learned import LearnedSelfModel
from ..query.oracle import DifferentiableOracle
from ..run import RunFolder, RunRecord
from ..train.checkpoint import load_tensors_with_metadata, save_tensors

HEAD_FILE = RunFolder.EE_HEAD
SCRATCH_FILE = RunFolder.EE_SCRATCH
REPORT_FILE = RunFolder.EE_REPORT


@dataclass(frozen=True)
class EEHeadConfig:
    """Training settings of the EE head (and of its scratch baseline)."""

    hidden: int = 64
    """Width of the head's hidden layer (the paper: 64)."""
    steps: int = 3000
    """Full-batch Adam steps."""
    lr: float = 1e-3
    """Learning rate of the head on frozen features (cosine decay to lr / 100)."""
    lr_scratch: float = 1e-4
    """Learning rate of the scratch baseline (kinematic branch + head)."""
    seed: int = 0
    """Seed of the head's (and the scratch network's) initialization."""
    threads: int = 1
    """torch CPU threads while training."""

    def __post_init__(self) -> None:
        for name in ("hidden", "steps", "threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise SelfModelError(f"EE head setting {name} must be a positive integer; got {v!r}")
        for name in ("lr", "lr_scratch"):
            if not getattr(self, name) > 0:
                raise SelfModelError(f"EE head setting {name} must be positive")


class EEHeadNet(nn.Module):
    """Features (B, F) -> EE point (B, 3) in network units: two layers (see the module docstring)."""

    def __init__(self, in_features: int, hidden: int = 64, kind: str = "siren", w0: float = 30.0) -> None:
        super().__init__()
        self.kind = kind
        if kind == "siren":
            self.layers = nn.Sequential(SineLayer(in_features, hidden, w0), siren_init_(nn.Linear(hidden, 3), w0, False))
        elif kind == "mlp":
            self.layers = nn.Sequential(nn.Linear(in_features, hidden), nn.SiLU(), nn.Linear(hidden, 3))
        else:
            raise SelfModelError(f"unknown EE head kind {kind!r}")

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return self.layers(f)


def head_kind(preset: str) -> str:
    return "siren" if preset == "paper" else "mlp"


def run_ee_data(run_dir: Path, data: Path | None, record: RunRecord | None = None):
    """(record, normalizer, joints by split, true EE points by split) of a run's dataset
    (``data``: that dataset moved elsewhere; :meth:`~selfmodel.run.RunRecord.dataset_folder`)."""
    rec = record if record is not None else RunFolder(run_dir).read()
    path = rec.dataset_folder(data)
    ds = Dataset(path)
    split = {k: np.asarray(v, dtype=np.int64) for k, v in rec.split.items()}
    for k in ("train", "test"):
        if len(split.get(k, [])) == 0:
            raise SelfModelError(f"run {run_dir} has no {k} poses in its split")
    ee = {k: ds.gather("ee_m", split[k]).astype(np.float64) for k in ("train", "val", "test") if len(split.get(k, []))}
    if any(not np.all(np.isfinite(v)) for v in ee.values()):
        raise SelfModelError(f"dataset {path} does not know the end-effector point of every pose (ee_m is NaN)")
    q = {k: ds.joints_rad[split[k]] for k in ee}
    return rec, rec.normalizer, q, ee


def _fit(params, predict, x_train, y_train, steps: int, lr: float, progress: bool = False, label: str = "EE head") -> float:
    opt = torch.optim.Adam(params, lr=lr)
    loss = torch.tensor(0.0)
    for s in tqdm(range(steps), desc=label, unit="step", disable=not progress, file=sys.stderr, mininterval=0.5):
        for g in opt.param_groups:
            g["lr"] = lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * s / steps)))
        loss = (predict(x_train) - y_train).abs().sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return float(loss.detach())


def _errors(pred_world: np.ndarray, ee: np.ndarray) -> dict:
    e = np.linalg.norm(pred_world - ee, axis=-1)
    return {"mean_m": float(e.mean()), "std_m": float(e.std()), "median_m": float(np.median(e)), "max_m": float(e.max()),
            "poses": int(len(e))}


def _torch_device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError) as e:
        raise SelfModelError(f"unknown device {name!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SelfModelError("--device cuda was asked for but no CUDA device is available")
    return dev


def train_ee_head(run_dir, scratch: bool = False, cfg: EEHeadConfig = EEHeadConfig(), data=None, *,
                  device: str = "cpu", progress: bool = False) -> dict:
    """Train the EE head of a run (``scratch=False``) or the scratch baseline (``True``) on
    ``device`` and save it in the run folder; ``progress``: a bar on stderr. Returns the report:
    test (and train) EE errors in metres, settings, time."""
    run = RunFolder(run_dir)
    dev = _torch_device(device)
    rec, norm, q, ee = run_ee_data(run.path, data)
    preset = rec.preset
    kind = head_kind(preset)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    try:
        torch.manual_seed(cfg.seed)
        y = {k: torch.as_tensor(norm.points_to_net(v), dtype=torch.float32, device=dev) for k, v in ee.items()}
        q_net = {k: torch.as_tensor(norm.joints_to_net(v), dtype=torch.float32, device=dev) for k, v in q.items()}
        if not scratch:
            model = LearnedSelfModel.load(run.path, record=rec).to(dev)
            with torch.no_grad():
                feats = {k: model.kinematic_features(torch.as_tensor(v, dtype=torch.float32, device=dev)).float()
                         for k, v in q.items()}
            head = EEHeadNet(feats["train"].shape[1], cfg.hidden, kind).to(dev)
            final = _fit(head.parameters(), head, feats["train"], y["train"], cfg.steps, cfg.lr, progress, "EE head")
            with torch.no_grad():
                pred = {k: norm.points_to_world(head(f).double()).cpu().numpy() for k, f in feats.items()}
            tensors = {f"head.{k}": v.cpu() for k, v in head.state_dict().items()}
            n_features = feats["train"].shape[1]
        else:
            net = build_model(preset, norm, rec.model_config, seed=cfg.seed).to(dev)
            if preset == "fast" and net.cfg.kinematics == "chain":  # the run's tree, random joints
                tree = LearnedSelfModel.load(run.path, record=rec).structure().joints
                net.chain.set_tree([j.parent for j in tree], [j.kind == "prismatic" for j in tree],
                                   [j.observed for j in tree])
            kin = net.kinematic_features
            with torch.no_grad():
                n_features = kin(q_net["train"][:1]).shape[1]
            head = EEHeadNet(n_features, cfg.hidden, kind).to(dev)
            mods = nn.ModuleDict({"net": net, "head": head})

            def predict(x):
                return head(kin(x))

            final = _fit(mods.parameters(), predict, q_net["train"], y["train"], cfg.steps, cfg.lr_scratch, progress,
                         "EE scratch network")
            with torch.no_grad():
                pred = {k: norm.points_to_world(predict(v).double()).cpu().numpy() for k, v in q_net.items()}
            tensors = {f"{k}": v.cpu() for k, v in mods.state_dict().items()}
    finally:
        torch.set_num_threads(old_threads)
    seconds = time.perf_counter() - t0
    report = {
        "which": "scratch" if scratch else "head",
        "preset": preset,
        "head_kind": kind,
        "features": int(n_features),
        "config": asdict(cfg),
        "final_train_l1_net": final,
        "seconds": seconds,
        "errors": {k: _errors(pred[k], ee[k]) for k in pred},
    }
    meta = {"format": "selfmodel-ee-head", "version": "1", "report": json.dumps(report)}
    save_tensors(run.ee_file(scratch), tensors, metadata=meta)
    _update_report(run, report)
    return report


def report_text(report: dict) -> str:
    """One line of a :func:`train_ee_head` report: the test EE error beside the paper's."""
    e = report["errors"]["test"]
    which = ("scratch network" if report["which"] == "scratch"
             else f"EE head ({report['head_kind']}, {report['features']} features)")
    return (f"{which}: test EE error {e['mean_m'] * 100:.2f} +- {e['std_m'] * 100:.2f} cm over {e['poses']} poses "
            f"(train {report['errors']['train']['mean_m'] * 100:.2f} cm; paper: 0.5 cm head, 1.3 cm scratch), "
            f"{report['seconds']:.1f} s")


def _update_report(run: RunFolder, report: dict) -> None:
    path = run.ee_report
    try:
        old = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        old = {}
    old[report["which"]] = report
    atomic_write_json(path, old)


class EEPredictor:
    """End-effector point of joints: torch (B, dof) radians -> (B, 3) world metres, differentiable.

    Build with :meth:`from_run` (a trained head on a learned model, or the scratch network),
    or :meth:`exact` (the oracle's exact FK).
    """

    def __init__(self, fn, name: str, report: dict | None = None) -> None:
        self._fn = fn
        self.name = name
        self.report = report or {}

    def __call__(self, q_rad: torch.Tensor) -> torch.Tensor:
        return self._fn(q_rad)

    @classmethod
    def exact(cls, oracle: DifferentiableOracle) -> "EEPredictor":
        """The exact EE point of a :class:`~selfmodel.query.oracle.DifferentiableOracle`."""
        return cls(oracle.ee_position, "exact")

    @classmethod
    def from_run(cls, run_dir, model: LearnedSelfModel | None = None, scratch: bool = False,
                 record: RunRecord | None = None) -> "EEPredictor":
        """Load ``ee_head.safetensors`` (on ``model``, default the run's LearnedSelfModel) or,
        with ``scratch``, ``ee_scratch.safetensors`` (``record``: the run's, when already read)."""
        run = RunFolder(run_dir)
        run_dir = run.path
        path = run.ee_file(scratch)
        if not path.exists():
            flag = " --scratch" if scratch else ""
            raise SelfModelError(f"run {run_dir} has no {path.name}; train it with `selfmodel ee-head --run {run_dir}{flag}`")
        tensors, meta = load_tensors_with_metadata(path)
        try:
            report = json.loads(meta.get("report", "{}"))
        except ValueError:
            raise SelfModelError(f"{path} has a malformed report in its metadata") from None
        rec = record if record is not None else run.read()
        norm = rec.normalizer
        kind = report.get("head_kind", head_kind(rec.preset))
        hidden = int(report.get("config", {}).get("hidden", 64))
        head = EEHeadNet(int(report.get("features", 0)) or 1, hidden, kind)
        head_state = {k[len("head."):]: v for k, v in tensors.items() if k.startswith("head.")}
        try:
            head.load_state_dict(head_state)
        except RuntimeError as e:
            raise SelfModelError(f"{path} does not fit the EE head: {str(e).splitlines()[0]}") from None
        head.eval().requires_grad_(False)
        if not scratch:
            model = model if model is not None else LearnedSelfModel.load(run_dir, record=rec)

            def fn(q):
                f = model.kinematic_features(q.float())
                return norm.points_to_world(head.to(f.device)(f.float()).to(q.dtype))

            return cls(fn, "head", report)
        net = build_model(rec.preset, norm, rec.model_config, seed=0)
        net_state = {k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}
        try:
            net.load_state_dict(net_state)
        except RuntimeError as e:
            raise SelfModelError(f"{path} does not fit the {rec.preset} network: {str(e).splitlines()[0]}") from None
        net.eval().requires_grad_(False)
        kin = net.kinematic_features

        def fn_scratch(q):
            q_net = norm.joints_to_net(q.float())
            net.to(q.device)
            return norm.points_to_world(head.to(q.device)(kin(q_net)).to(q.dtype))

        return cls(fn_scratch, "scratch", report)
