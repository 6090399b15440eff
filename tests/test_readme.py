"""The README's Python blocks run as written (issue 11, item 3).

Every ```python block of README.md is read when the tests are collected, so a block someone
adds is covered without touching this file. The blocks run in README order in ONE shared
namespace: the README means them to build on each other (the "Self-models" block uses ``q``
from the "Python API" block, the planning block uses ``model``), as a reader pasting them into
one Python session would. They run in a fresh temporary folder as the working directory, so
the README's relative paths (``data/wx200``, ``runs/wx200-fast``, ``pose0.ply``) land there.

Two things differ from a reader's session, both listed here and nowhere else:

* ``SUBSTITUTIONS``: text replaced in the code before it runs: budgets only (pose counts, the
  rig's resolution, training length), so that the whole README takes seconds. Each entry must
  still match the README (:func:`test_every_substitution_matches_the_readme`), so the table
  cannot silently go stale, and a replacement never adds a line, so a traceback names the
  README's own line (the code is compiled with README.md as its file name).
* ``PREREQUISITES``: what the README says must exist before a block and makes elsewhere (a
  command of its command-line section): run with the real commands, on tiny settings, right
  before the first block that mentions it.

The ```json rig example must load as a :class:`selfmodel.collect.RigConfig`.
"""

from __future__ import annotations

import json
import traceback
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"

#: (README text, replacement, why). Applied to every Python block, in this order.
SUBSTITUTIONS: tuple[tuple[str, str, str], ...] = (
    ('collect_dataset("data/wx200", robot, 1000, workers=2)',
     'collect_dataset("data/wx200", robot, 120, workers=1, rig=TINY_RIG, progress=False)',
     "1,000 poses at 640 x 480 take minutes; 120 poses is about the least the fast preset trains a "
     "4-joint arm on (its chain estimate needs 108 training poses), on a 160 x 120 rig"),
    ('preset_config("fast", minutes=15)',
     'preset_config("fast", steps=40, poses_per_step=4, points_per_pose=512, val_every_s=1e9, '
     'checkpoint_every_s=1e9, threads=1, fast={"chain_init": TINY_CHAIN})',
     "15 minutes of training -> 40 steps, and a coarser chain search (seconds instead of ~25 s on 120 poses)"),
)


def _tiny_rig():
    from conftest import small_rig

    return small_rig(points=1024)


def _tiny_chain():
    from selfmodel.train.chain_init import ChainInitConfig

    return ChainInitConfig(search_poses=30, points_per_pose=512, screen_points=5000, search=((0.2, 5), (0.02, 3)),
                           tilt_search=((0.45, 5), (0.05, 3)), refine_rounds=1)


#: Names the substitutions use, put into the namespace before the first block.
STAND_INS = {"TINY_RIG": _tiny_rig, "TINY_CHAIN": _tiny_chain}


def _collect_elbow90() -> None:
    from selfmodel.cli import main

    Path("rig.json").write_text(json.dumps(_tiny_rig().to_dict()))
    assert main(["collect", "--robot", "wx200", "--poses", "6", "--out", "data/elbow90", "--damage",
                 "stuck:elbow:90", "--rig", "rig.json", "--quiet"]) == 0


def _ee_head() -> None:
    from selfmodel.cli import main

    assert main(["ee-head", "--run", "runs/wx200-fast", "--steps", "300"]) == 0


#: (text in a block, what, how): done before the first block holding the text.
PREREQUISITES = (
    ('"data/elbow90"', "`selfmodel collect --robot wx200 --poses 56 --out data/elbow90 --damage stuck:elbow:90` "
     "(6 poses, tiny rig)", _collect_elbow90),
    ("EEPredictor.from_run(", "`selfmodel ee-head --run runs/wx200-fast` (300 steps)", _ee_head),
)


# ----------------------------------------------------------------------------------------------
def readme_blocks(lang: str) -> list[tuple[int, str]]:
    """(line number of the block's first code line, code) of every ```lang block of README.md."""
    blocks, start, lines = [], None, []
    for n, line in enumerate(README.read_text().splitlines(), 1):
        if start is None:
            if line.strip() == f"```{lang}":
                start, lines = n + 1, []
        elif line.strip() == "```":
            blocks.append((start, "\n".join(lines) + "\n"))
            start = None
        else:
            lines.append(line)
    assert start is None, f"README.md: the ```{lang} block opened at line {start - 1} is never closed"
    return blocks


def substituted(code: str) -> str:
    for old, new, _ in SUBSTITUTIONS:
        code = code.replace(old, new)
    return code


BLOCKS = readme_blocks("python")


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 3, "README.md lost its Python examples (or this test's parser broke)"


def test_every_substitution_matches_the_readme():
    code = "".join(c for _, c in BLOCKS)
    for old, new, why in SUBSTITUTIONS:
        assert old in code, f"the substitution {old!r} ({why}) no longer matches README.md: update SUBSTITUTIONS"
        assert "\n" not in new, "a replacement must not add lines (tracebacks name README lines)"


class _Session:
    """The shared namespace and the working folder; blocks run at most once, in order."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.ns: dict = {"__name__": "readme"}
        self.done = 0
        self.failed: int | None = None
        self.prepared: set[str] = set()

    def run_through(self, k: int) -> None:
        while self.done <= k:
            i = self.done
            line, code = BLOCKS[i]
            if self.failed is not None:
                pytest.fail(f"the block at README.md line {BLOCKS[self.failed][0]} failed; this one builds on it")
            self.done = i + 1
            error, stage = None, "the block"
            try:
                for trigger, what, make in PREREQUISITES:
                    if trigger in code and trigger not in self.prepared:
                        stage = f"its prerequisite {what}"
                        make()
                        self.prepared.add(trigger)
                stage = "the block"
                exec(compile("\n" * (line - 1) + substituted(code), str(README), "exec"), self.ns)
            except Exception:
                error = traceback.format_exc(limit=-8)
            if error is not None:
                self.failed = i
                pytest.fail(f"the Python block at README.md line {line} does not run ({stage} failed):\n{error}",
                            pytrace=False)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    import torch

    folder = tmp_path_factory.mktemp("readme")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        s = _Session(folder)
        s.ns.update({k: make() for k, make in STAND_INS.items()})
        yield s
        robot = s.ns.get("robot")
        if robot is not None and hasattr(robot, "close"):
            robot.close()
    torch.set_num_threads(threads)


@pytest.mark.parametrize("k", range(len(BLOCKS)), ids=[f"line{line}" for line, _ in BLOCKS])
def test_readme_python_block_runs(session, k):
    session.run_through(k)


def test_readme_comments_hold(session):
    """The shapes the README's comments promise, on what its blocks made (names as the README's)."""
    import numpy as np

    session.run_through(len(BLOCKS) - 1)
    ns = session.ns
    robot, q, ds, model = ns["robot"], ns["q"], ns["ds"], ns["model"]
    L, N = len(robot.link_names), ds.points_per_pose
    assert ns["T_world_link"].shape == (L, 4, 4)
    assert robot.link_transforms(np.stack([q, q])).shape == (2, L, 4, 4)
    assert ns["p_ee"].shape == (3,)
    assert ns["obs"].points_m.shape == ns["obs"].normals.shape and ns["obs"].points_m.shape[1] == 3
    pose = ns["pose"]
    assert pose.joints_rad.shape == (robot.dof,) and pose.points_m.shape == pose.normals.shape == (N, 3)
    assert ns["pts"].shape == (32, N, 3)
    pw = ns["points_world_m"]
    assert pw.shape == (N, 3)
    assert ns["d"].shape == (N,) and ns["inside"].shape == (N,) and ns["inside"].dtype == bool
    assert model.sdf(np.stack([pw, pw]), q).shape == (2, N)        # (B, N, 3) points
    assert model.sdf(pw, np.stack([q, q])).shape == (2, N)         # (B, dof) joints
    assert ns["feat"].ndim == 1
    assert ns["bound"].shape == (N,) and np.all(ns["bound"] >= 0)
    assert ns["mesh"].volume > 0                                   # the belief mesh winds outward


def test_readme_rig_json_loads():
    from selfmodel.collect import RigConfig

    blocks = readme_blocks("json")
    rigs = [json.loads(c) for _, c in blocks if '"cameras"' in c]
    assert rigs, "README.md has no rig JSON example"
    for d in rigs:
        rig = RigConfig.from_dict(d)
        assert len(rig.cameras) == len(d["cameras"])
        assert rig.fusion.points_per_pose == d["fusion"]["points_per_pose"]
