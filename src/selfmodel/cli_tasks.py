"""The planning subcommands: ``selfmodel task touch-any|touch-ee|avoid`` and ``selfmodel ee-head``."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import tyro

from .errors import SelfModelError
from .run import RunFolder
from .tasks.ee_head import EEHeadConfig, report_text, train_ee_head
from .tasks.experiment import AvoidOptions, load_subject, markdown, oracle_subject, run_task, set_threads
from .tasks.touch import TouchOptions


@dataclass(frozen=True)
class DescentOptions(TouchOptions):
    """The joint-space descent's settings (:class:`~selfmodel.tasks.touch.TouchOptions`); its
    seed is the task's --seed."""

    seed: tyro.conf.Suppress[int] = 0


@dataclass(frozen=True)
class Task:
    """Run one of the paper's planning tasks on N seeded problems through a self-model (a run's,
    or with --oracle the exact one), score every answer against the true geometry, and write
    RESULT.json and RESULT.md (the paper's table)."""

    kind: tyro.conf.Positional[Literal["touch-any", "touch-ee", "avoid"]]
    """'touch-any' (touch a 4 cm sphere with any part), 'touch-ee' (with the end effector; the
    lambda sweep and the scratch EE network) or 'avoid' (with the EE, around a 20 cm cube; OMPL)."""
    run: Path | None = None
    """Run folder of the self-model (omit with --oracle)."""
    oracle: bool = False
    """Use the exact SDF of the true geometry of --robot as the self-model (the upper bound)."""
    robot: str = "wx200"
    """With --oracle: the built-in robot."""
    data: Path | None = None
    """The run's dataset, if it moved since training (default: where run.json says; it must be that dataset)."""
    n: int = 100
    """Number of tasks."""
    seed: int = 0
    """Seed of the tasks and of the descent's initial joint sets (the same seed gives the same tasks for every model)."""
    out: Path | None = None
    """Output folder (default RUN/tasks, or tasks-oracle-ROBOT with --oracle)."""
    overwrite: bool = False
    """Replace existing result files."""
    touch: Annotated[DescentOptions, tyro.conf.OmitArgPrefixes] = DescentOptions()
    """The joint-space descent (flags without a prefix)."""
    avoid: Annotated[AvoidOptions, tyro.conf.OmitArgPrefixes] = AvoidOptions()
    """The avoid task's collision check and planner (flags without a prefix)."""
    bake: bool = True
    """Answer a fast run from its part networks baked on grids (about twice as fast, within about
    0.1 mm of the networks, the bound widened by the difference; the grids are kept in the run
    folder for the next command); --no-bake: from the networks themselves. A paper run and the
    oracle have no part networks: they answer as they are."""
    threads: int = 1
    """torch CPU threads."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        if self.oracle == (self.run is not None):
            raise SelfModelError("give --run RUN (a trained self-model) or --oracle (the exact one), not both"
                                 if self.oracle else "give --run RUN (a trained self-model) or --oracle (the exact one)")
        if self.threads < 1:
            raise SelfModelError(f"--threads must be at least 1; got {self.threads}")
        out = self.out or (Path(f"tasks-oracle-{self.robot}") if self.oracle else RunFolder(self.run).tasks)
        set_threads(self.threads)
        subject = (oracle_subject(self.robot, self.device) if self.oracle
                   else load_subject(self.run, self.device, data=self.data, bake=None if self.bake else False))
        res, files = run_task(subject, self.kind, out, self.n, self.seed, replace(self.touch, seed=self.seed), self.avoid,
                              overwrite=self.overwrite, progress=not self.quiet)
        print(markdown(res))
        print(f"wrote {files[0]} and {files[1]}")


@dataclass(frozen=True)
class EEHead:
    """Train the end-effector head on a run's frozen kinematic features (two layers, L1 on the
    training poses' EE points), or with --scratch the same network from random init; report the
    test EE error and save the weights in the run folder."""

    run: Path
    """Run folder."""
    scratch: bool = False
    """Train the from-scratch baseline (kinematic branch + head, random init) instead."""
    data: Path | None = None
    """Dataset (default: the one the run was trained on)."""
    config: Annotated[EEHeadConfig, tyro.conf.OmitArgPrefixes] = EEHeadConfig()
    """The head's training settings (flags without a prefix)."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the head trains."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        rep = train_ee_head(self.run, self.scratch, self.config, self.data, device=self.device, progress=not self.quiet)
        print(report_text(rep))
        print(f"saved in {self.run}")


__all__ = ["DescentOptions", "EEHead", "Task"]
