"""The planning subcommands: ``selfmodel task touch-any|touch-ee|avoid`` and ``selfmodel ee-head``."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from .errors import SelfModelError
from .run import RunFolder


def _progress(label: str):
    def show(i: int, n: int) -> None:
        print(f"\r[{label}] {i}/{n} tasks", end="" if i < n else "\n", file=sys.stderr, flush=True)

    return show


@dataclass(frozen=True)
class Task:
    """Run one of the paper's planning tasks on N seeded problems through a self-model, score every
    answer against the true geometry, and write RESULT.json and RESULT.md (the paper's table)."""

    kind: tyro.conf.Positional[Literal["touch-any", "touch-ee", "avoid"]]
    """'touch-any' (touch a 4 cm sphere with any part), 'touch-ee' (with the end effector; the
    lambda sweep and the scratch EE network) or 'avoid' (with the EE, around a 20 cm cube; OMPL)."""
    run: str
    """A run folder, or 'oracle' (the exact self-model, the upper bound)."""
    robot: str = "wx200"
    """With --run oracle: the built-in robot."""
    n: int = 100
    """Number of tasks."""
    seed: int = 0
    """Seed of the tasks (the same seed gives the same tasks for every model)."""
    out: Path | None = None
    """Output folder (default RUN/tasks, or tasks-oracle-ROBOT for the oracle)."""
    overwrite: bool = False
    """Replace existing result files."""
    starts: int = 64
    """Initial joint sets optimized at once."""
    iterations: int = 150
    """Adam steps at most."""
    lr: float = 0.05
    """Adam learning rate on the joints, radians."""
    points: int = 32
    """Points on the sphere where the SDF is queried."""
    tolerance: float = 0.005
    """Predicted distance (m) above which an answer is reported 'unreachable'."""
    planner: Literal["rrtconnect", "rrtstar"] = "rrtconnect"
    """avoid: OMPL planner (RRT* as in the paper, or RRTConnect); the path is simplified."""
    rule: Literal["both", "min", "sum"] = "both"
    """avoid: collision rule: 'min' (min SDF over the obstacle points <= margin), 'sum' (the
    paper's: sum of SDF <= tau) or both."""
    margin: float = 0.02
    """avoid: safety margin of the min rule, metres."""
    tau: float | None = None
    """avoid: threshold of the sum rule (sum of SDF, metres); default calibrated on the model."""
    time_limit: float = 2.0
    """avoid: seconds per plan (goal search + planning)."""
    threads: int = 1
    """torch CPU threads."""

    def execute(self) -> None:
        import torch

        from .tasks.experiment import load_subject, markdown, run_avoid, run_touch_any, run_touch_ee
        from .tasks.touch import TouchOptions

        if self.n < 1:
            raise SelfModelError(f"--n must be at least 1; got {self.n}")
        if self.threads < 1:
            raise SelfModelError(f"--threads must be at least 1; got {self.threads}")
        out = self.out or (Path(f"tasks-oracle-{self.robot}") if self.run == "oracle" else RunFolder(self.run).tasks)
        stem = f"{self.kind}-n{self.n}-s{self.seed}"
        files = [out / f"{stem}.json", out / f"{stem}.md"]
        for f in files:
            if f.exists() and not self.overwrite:
                raise SelfModelError(f"output file exists: {f} (use --overwrite)")
        opts = TouchOptions(starts=self.starts, iterations=self.iterations, lr=self.lr, points=self.points,
                            tolerance_m=self.tolerance, seed=self.seed)
        torch.set_num_threads(self.threads)
        subject = load_subject(self.run, self.robot)
        prog = _progress(self.kind)
        if self.kind == "touch-any":
            res = run_touch_any(subject, self.n, self.seed, opts, progress=prog)
        elif self.kind == "touch-ee":
            res = run_touch_ee(subject, self.n, self.seed, opts, progress=prog)
        else:
            rules = ("min", "sum") if self.rule == "both" else (self.rule,)
            res = run_avoid(subject, self.n, self.seed, opts, rules=rules, planner=self.planner, margin_m=self.margin,
                            tau=self.tau, time_limit_s=self.time_limit, progress=prog)
        table = markdown(res)
        from ._io import atomic_write_bytes

        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SelfModelError(f"cannot create {out}: {e.strerror or e}") from None
        atomic_write_bytes(files[0], json.dumps(res, indent=1).encode())
        atomic_write_bytes(files[1], table.encode())
        print(table)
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
    steps: int = 3000
    """Full-batch Adam steps."""
    seed: int = 0
    """Seed of the initialization."""
    threads: int = 1
    """torch CPU threads."""

    def execute(self) -> None:
        from .tasks.ee_head import EEHeadConfig, train_ee_head

        rep = train_ee_head(self.run, self.scratch, EEHeadConfig(steps=self.steps, seed=self.seed, threads=self.threads),
                            self.data)
        e = rep["errors"]["test"]
        which = "scratch network" if self.scratch else f"EE head ({rep['head_kind']}, {rep['features']} features)"
        print(f"{which}: test EE error {e['mean_m'] * 100:.2f} +- {e['std_m'] * 100:.2f} cm over {e['poses']} poses "
              f"(train {rep['errors']['train']['mean_m'] * 100:.2f} cm; paper: 0.5 cm head, 1.3 cm scratch), "
              f"{rep['seconds']:.1f} s")
        print(f"saved in {self.run}")
