"""The resilience subcommands of ``selfmodel``: ``diagnose``, ``adapt`` and
``damage-experiment`` (registered in :mod:`selfmodel.cli`)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from .damage.experiment import ExperimentConfig
from .damage.recover import AdaptConfig
from .errors import SelfModelError
from .run import RunFolder, RunRecord


def _write_json(path: Path | None, obj: dict) -> None:
    if path is None:
        return
    from ._io import atomic_write_json

    atomic_write_json(Path(path), obj)


@dataclass(frozen=True)
class Diagnose:
    """Detect and identify a change of the body from observations: the prediction error at the
    commanded joints against the intact robot's, then the joint angles that explain each cloud
    (random search) compared with the commands. Prints the diagnosis (or JSON)."""

    data: Path
    """Dataset of observations to diagnose (e.g. collected with --damage)."""
    run: Path | None = None
    """Run folder of the self-model (omit with --oracle)."""
    intact: Path | None = None
    """Intact reference dataset (default: the run's training dataset)."""
    poses: int = 5
    """Diagnose the first N poses of --data."""
    oracle: bool = False
    """Use the exact SDF of the intact robot's true geometry as the self-model (an upper bound; needs --intact without --run)."""
    always_identify: bool = False
    """Infer the joints even when no change is detected."""
    json: bool = False
    """Print JSON instead of text."""
    out: Path | None = None
    """Also write the JSON record to this file."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        import torch

        from .damage.diagnose import diagnose
        from .data import Dataset

        torch.set_num_threads(1)  # small batches: one thread is fastest, and leaves the other cores alone
        model, intact = _model_and_reference(self.run, self.intact, self.oracle)
        dg, rec = diagnose(model.to(self.device), Dataset(self.data), intact, poses=self.poses,
                           always_identify=self.always_identify, progress=not self.quiet and not self.json)
        _write_json(self.out, rec)
        if self.json:
            print(json.dumps(rec, indent=2))
        else:
            print(dg.text())
            if self.out is not None:
                print(f"\nwrote {self.out}")


def _model_and_reference(run: Path | None, intact: Path | None, oracle: bool):
    from .data import Dataset

    if oracle:
        if intact is None and run is None:
            raise SelfModelError("--oracle needs --intact DATA (or --run RUN for its dataset)")
        from .query import OracleSelfModel

        ref = Dataset(intact) if intact is not None else _run_dataset(RunFolder(run).read())
        return OracleSelfModel(ref.robot), ref
    if run is None:
        raise SelfModelError("give --run RUN (a trained self-model), or --oracle with --intact DATA")
    from .query.learned import LearnedSelfModel

    model = LearnedSelfModel.load(run)
    ref = Dataset(intact) if intact is not None else _run_dataset(model.record)
    return model, ref


def _run_dataset(record: RunRecord):
    from .data import Dataset
    from .data.format import MANIFEST

    p = record.dataset_path or Path("")
    if not (p / MANIFEST).exists():
        raise SelfModelError(f"no intact reference: the run's dataset {p} is not here; pass --intact DATA")
    return Dataset(p)


@dataclass(frozen=True)
class Adapt:
    """Recover: continue training a self-model on a few observations of the changed robot
    (the training split of --data) into a NEW run folder (the original is kept), measuring the
    Chamfer-L1 of the belief to the changed robot's true shape every --report-every epochs."""

    run: Path
    """Run folder of the self-model to adapt (not modified)."""
    data: Path
    """Dataset of new observations (its training split is trained on; the paper used 50)."""
    out: Path
    """The new run folder."""
    eval_data: Path | None = None
    """Dataset whose held-out poses measure the belief (default: --data's val and test poses)."""
    config: Annotated[AdaptConfig, tyro.conf.OmitArgPrefixes] = AdaptConfig()
    """How to fine-tune and how to measure it (flags without a prefix)."""
    overwrite: bool = False
    """Replace an existing run at --out (never the original)."""
    json: bool = False
    """Print JSON instead of text."""
    quiet: bool = False
    """No progress bars."""

    def execute(self) -> None:
        from .damage.recover import adapt, text

        cfg = self.config
        log = None if self.json or self.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
        res = adapt(self.run, self.data, self.out, cfg, eval_data=self.eval_data, overwrite=self.overwrite,
                    progress=not self.quiet and not self.json, log=log)
        if self.json:
            print(json.dumps(res, indent=2))
        else:
            print(text(res))
            print(f"wrote {RunFolder(self.out).adapt}")


@dataclass(frozen=True)
class DamageExperiment:
    """The paper's resiliency test in simulation: for each damage case, collect observations
    of the damaged robot, detect (error gap), identify (inferred vs commanded angles) and
    recover (Chamfer-L1 every few epochs of adaptation). Writes OUT/experiment.json and .md."""

    run: Path
    """Run folder of the intact self-model (its dataset gives the robot, rig and intact reference)."""
    out: Path | None = None
    """Output folder (default: RUN-damage next to the run); finished collections are reused."""
    data: Path | None = None
    """The run's dataset, if it moved since training (default: where run.json says; it must be that dataset)."""
    experiment: Annotated[ExperimentConfig, tyro.conf.OmitArgPrefixes] = ExperimentConfig()
    """The cases, observation counts and adaptation settings (flags without a prefix)."""
    json: bool = False
    """Print JSON instead of Markdown."""
    quiet: bool = False
    """No progress bars and no log lines."""

    def execute(self) -> None:
        from .damage.experiment import experiment_text, run_experiment

        out = self.out or RunFolder(self.run).damage
        cfg = self.experiment
        log = (lambda s: None) if self.json or self.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
        res = run_experiment(self.run, out, cfg, progress=not self.quiet and not self.json, log=log, data=self.data)
        if self.json:
            print(json.dumps(res, indent=2))
        else:
            print(experiment_text(res))
            print(f"wrote {out / RunFolder.DAMAGE_EXPERIMENT} and {out / RunFolder.DAMAGE_EXPERIMENT_MD}")


__all__ = ["Adapt", "DamageExperiment", "Diagnose"]
