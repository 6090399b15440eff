"""The command line: every subcommand's help, and bad input -> one line, non-zero, no traceback."""

import dataclasses
import json
import typing
from pathlib import Path

import numpy as np
import pytest

from selfmodel.cli import SUBCOMMANDS, _parse, main
from selfmodel.robots.registry import ASSETS
from conftest import fails_cleanly as _fails_cleanly




# ----------------------------------------------------------------------------------------
# every subcommand, from the command table: its help, and its minimal arguments parsed
# ----------------------------------------------------------------------------------------
def _field_docs(cls) -> dict[str, str]:
    """The docstring under each field of a dataclass and of its bases (as tyro reads them)."""
    import ast
    import inspect
    import textwrap

    docs: dict[str, str] = {}
    for c in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):
        body = ast.parse(textwrap.dedent(inspect.getsource(c))).body[0].body
        for a, b in zip(body, body[1:]):
            if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
                    and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)):
                docs[a.target.id] = b.value.value
    return docs


def _leaf_fields(cls):
    """(field name, docstring, positional) of every option a subcommand's dataclass declares,
    nested configs walked; fields tyro suppresses are left out."""
    hints = typing.get_type_hints(cls, include_extras=True)
    docs = _field_docs(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        extras = typing.get_args(hint)[1:] if typing.get_origin(hint) is typing.Annotated else ()
        inner = typing.get_args(hint)[0] if extras else hint
        if any("Suppress" in repr(e) for e in extras):
            continue
        if dataclasses.is_dataclass(inner):
            yield from _leaf_fields(inner)
        else:
            yield f.name, docs.get(f.name, ""), any("Positional" in repr(e) for e in extras)


def _squeeze(text: str) -> str:
    """Help text without colour codes, box borders or whitespace: wrapping cannot split a match."""
    import re

    return "".join(re.sub(r"\x1b\[[0-9;]*m|[│╭╮╰╯─|]", " ", text).split())


@pytest.mark.parametrize("cmd", list(SUBCOMMANDS))
def test_every_subcommand_has_help(cmd, capsys):
    """`selfmodel CMD --help` exits 0 and shows every option of CMD (nested configs too) with its docstring."""
    import re

    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: selfmodel {cmd}")
    squeezed = _squeeze(text)
    fields = list(_leaf_fields(SUBCOMMANDS[cmd]))
    assert fields
    for name, doc, positional in fields:
        if not positional:
            flag = name.rstrip("_").replace("_", "-")
            assert re.search(rf"(?:--|\.){re.escape(flag)}(?![\w-])", text), f"{cmd}: no --{flag} in its help"
        first_words = " ".join(doc.split()[:5])
        assert first_words and _squeeze(first_words) in squeezed, f"{cmd} --help does not show {name}: {first_words!r}"


#: The least each subcommand needs to parse (paths need not exist: nothing runs).
MINIMAL_ARGS = {
    "robots": [],
    "collect": ["--out", "d"],
    "ingest": ["--format", "cloud", "--src", "s", "--out", "d"],
    "plan-poses": ["--out", "p.csv", "--n", "5"],
    "info": ["--data", "d"],
    "export-ply": ["--data", "d", "--pose", "0", "--out", "p.ply"],
    "train": ["--data", "d", "--out", "r"],
    "eval": ["--run", "r"],
    "interpolate": ["--run", "r", "--from=0,0", "--to=1,1"],
    "demo": [],
    "task": ["touch-any", "--oracle"],
    "ee-head": ["--run", "r"],
    "diagnose": ["--data", "d", "--oracle"],
    "adapt": ["--run", "r", "--data", "d", "--out", "o"],
    "damage-experiment": ["--run", "r"],
    "view": ["--run", "r"],
    "render": ["--run", "r"],
    "figures": ["--run", "r"],
    "report": ["--run", "r"],
    "structure": ["--run", "r"],
    "export-urdf": ["--run", "r", "--out", "o"],
    "export-mesh": ["--run", "r", "--q", "0", "--out", "m.glb"],
}


def test_minimal_arguments_table_covers_every_subcommand():
    assert set(MINIMAL_ARGS) == set(SUBCOMMANDS)


@pytest.mark.parametrize("cmd", list(SUBCOMMANDS))
def test_every_subcommand_parses_its_minimal_arguments(cmd, tmp_path, monkeypatch):
    """Parsing alone (no execute) gives the subcommand's dataclass with its defaults, and touches no file."""
    monkeypatch.chdir(tmp_path)
    args = _parse([cmd, *MINIMAL_ARGS[cmd]])
    assert type(args) is SUBCOMMANDS[cmd]
    assert not any(tmp_path.iterdir())


def test_train_flags_are_the_train_config_over_the_preset():
    """--preset picks the defaults of every TrainConfig field (wherever it stands); flags override them."""
    from selfmodel.train import PRESETS

    assert _parse(["train", "--data", "d", "--out", "r"]).config == PRESETS["fast"]
    paper = _parse(["train", "--data", "d", "--out", "r", "--preset", "paper"]).config
    assert paper == PRESETS["paper"]
    args = _parse(["train", "--lr", "1e-3", "--data", "d", "--out", "r", "--preset=paper", "--minutes", "2",
                   "--fast.samples.surface", "64", "--steps", "7", "--fast.chain-init.structure", "chain",
                   "--fast.max-poses", "50", "--fast.evidence.calibration-rot-deg", "0.3"])
    fast = PRESETS["paper"].fast
    assert args.config == dataclasses.replace(PRESETS["paper"], lr=1e-3, minutes=2.0, steps=7, fast=dataclasses.replace(
        fast, max_poses=50, samples=dataclasses.replace(fast.samples, surface=64),
        chain_init=dataclasses.replace(fast.chain_init, structure="chain"),
        evidence=dataclasses.replace(fast.evidence, calibration_rot_deg=0.3)))
    from selfmodel.errors import SelfModelError

    with pytest.raises(SelfModelError, match="unrecognized options: --samples.surface"):  # the flat flags of before
        _parse(["train", "--data", "d", "--out", "r", "--samples.surface", "64"])
    assert _parse(["train", "--data", "d", "--out", "r", "--preset", "fast", "--lr", "5e-5"]).config.poses_per_step == 8


def test_train_flags_reach_the_run(box_arm_dataset, tmp_path, capsys):
    """A nested TrainConfig flag given to `selfmodel train` is what the run trained with."""
    out = tmp_path / "r"
    assert main(["train", "--data", str(box_arm_dataset), "--out", str(out), "--steps", "2", "--lr", "0.001",
                 "--fast.samples.surface", "64", "--quiet"]) == 0
    assert capsys.readouterr().out.startswith("trained fast for 2 steps")
    rec = json.loads((out / "run.json").read_text())
    assert rec["train_config"]["lr"] == 0.001 and rec["train_config"]["fast"]["samples"]["surface"] == 64
    assert "samples" not in rec["train_config"]  # the nested layout (train_config_from_dict reads both)
    assert rec["train_config"]["poses_per_step"] == 8 and rec["status"]["step"] == 2


def test_train_help_shows_the_presets_defaults(capsys):
    from selfmodel.train import PRESETS

    for preset in ("fast", "paper"):
        with pytest.raises(SystemExit):
            main(["train", "--preset", preset, "--help"])
        squeezed = _squeeze(capsys.readouterr().out)
        lr = PRESETS[preset].lr
        assert _squeeze(f"--lr FLOAT Peak learning rate (Adam; cosine decay to 5% over the budget). (default: {lr})") in squeezed
        for flag in ("--fast.samples.surface INT", "--fast.chain-init.structure", "--fast.max-poses INT",
                     "--fast.evidence.calibration-rot-deg", "--fast.registration.enabled", "--fast.truncation-m FLOAT"):
            assert _squeeze(flag) in squeezed, f"{preset}: no {flag} in `selfmodel train --help`"


def test_nested_options_reach_their_configs():
    """task nests TouchOptions and AvoidOptions, adapt AdaptConfig, ee-head EEHeadConfig, demo DemoConfig."""
    from selfmodel.damage.recover import AdaptConfig
    from selfmodel.demo import DemoConfig
    from selfmodel.tasks.ee_head import EEHeadConfig

    t = _parse(["task", "avoid", "--run", "r", "--starts", "8", "--tolerance-m", "0.01", "--margin-m", "0.03",
                "--time-limit-s", "1.5", "--rule", "min", "--seed", "4", "--device", "cuda", "--quiet"])
    assert (t.touch.starts, t.touch.tolerance_m, t.avoid.margin_m, t.avoid.time_limit_s, t.avoid.rules) == (
        8, 0.01, 0.03, 1.5, ("min",))
    assert (t.seed, t.device, t.quiet, t.oracle, t.run) == (4, "cuda", True, False, Path("r"))
    a = _parse(["adapt", "--run", "r", "--data", "d", "--out", "o", "--epochs", "3", "--device", "cuda"])
    assert a.config == AdaptConfig(epochs=3, device="cuda")
    assert _parse(["ee-head", "--run", "r", "--steps", "9"]).config == EEHeadConfig(steps=9)
    assert _parse(["demo", "--quick", "--out", "x"]).config == DemoConfig(quick=True, out=Path("x"))


@pytest.mark.parametrize(
    "argv, says",
    [
        (["task", "touch-any"], "give --run RUN (a trained self-model) or --oracle"),
        (["task", "touch-any", "--run", "r", "--oracle"], "not both"),
        (["task", "touch-any", "--oracle", "--n", "0"], "--n must be at least 1; got 0"),
        (["task", "touch-any", "--oracle", "--starts", "0"], "touch option starts must be a positive integer"),
        (["task", "avoid", "--oracle", "--time-limit-s", "0"], "avoid option time_limit_s must be a positive number"),
        (["task", "avoid", "--oracle", "--margin-m", "-0.01"], "avoid option margin_m must be a number of metres >= 0"),
        (["demo", "--minutes", "0"], "--minutes must be positive"),
        (["demo", "--tasks", "0"], "--tasks must be at least 1"),
        (["train", "--data", "d", "--out", "r", "--preset", "nosuch"], "invalid choice 'nosuch' for argument '--preset'"),
        (["interpolate", "--run", "r", "--from=0", "--to=0", "--steps", "3"], "unrecognized or misplaced options: --steps"),
        (["render", "--run", "r", "--joints=0"], "unrecognized options: --joints"),
    ],
)
def test_bad_flags_are_one_line(argv, says, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _fails_cleanly(capsys, argv, says)
    assert not any(tmp_path.iterdir())


def test_robots_list_and_show(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    for name in ("wx200", "kuka_iiwa", "panda", "xarm6"):
        assert name in out
    assert main(["robots", "show", "wx200"]) == 0
    out = capsys.readouterr().out
    assert "wx200.urdf" in out and "wrist_angle" in out and "-2.1468" in out


def test_collect_info_export(tmp_path, small_rig_json, capsys):
    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "4", "--rig", str(small_rig_json), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["info", "--data", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["poses"] == 4 and s["robot"] == "wx200"
    assert main(["export-ply", "--data", str(out), "--pose", "1", "--out", str(tmp_path / "p.ply")]) == 0
    _fails_cleanly(capsys, ["export-ply", "--data", str(out), "--pose", "1", "--out", str(tmp_path / "p.ply")], "exists")
    _fails_cleanly(capsys, ["export-ply", "--data", str(out), "--pose", "9", "--out", str(tmp_path / "q.ply")], "out of range")


def test_unknown_robot(capsys):
    _fails_cleanly(capsys, ["robots", "show", "r2d2"], "unknown robot")


def test_missing_urdf(tmp_path, capsys):
    _fails_cleanly(capsys, ["collect", "--robot", str(tmp_path / "x.urdf"), "--out", str(tmp_path / "o"),
                            "--joints", "a", "--ee-link", "b"], "URDF not found")
    assert not (tmp_path / "o").exists()


def test_malformed_urdf(tmp_path, capsys):
    p = tmp_path / "bad.urdf"
    p.write_text("<robot name='x'><link name='a'></robot>")
    _fails_cleanly(capsys, ["collect", "--robot", str(p), "--out", str(tmp_path / "o"), "--joints", "a",
                            "--ee-link", "a"], "malformed URDF")


def test_urdf_referencing_missing_meshes(tmp_path, capsys):
    p = tmp_path / "m.urdf"
    p.write_text("<robot name='m'><link name='a'><visual><geometry><mesh filename='package://m/gone.stl'/>"
                 "</geometry></visual></link></robot>")
    _fails_cleanly(capsys, ["robots", "show", str(p), "--joints", "j", "--ee-link", "a"], "mesh that does not exist")


def test_joint_not_in_urdf(tmp_path, capsys):
    _fails_cleanly(capsys, ["collect", "--robot", str(ASSETS / "wx200.urdf"), "--joints", "waist", "knee",
                            "--ee-link", "ee_link", "--out", str(tmp_path / "o")], "'knee' is not in")


def test_output_folder_exists(tmp_path, small_rig_json, capsys):
    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "2", "--rig", str(small_rig_json), "--quiet"]) == 0
    _fails_cleanly(capsys, ["collect", "--out", str(out), "--poses", "2", "--rig", str(small_rig_json)], "already exists")
    assert main(["info", "--data", str(out)]) == 0


def test_unwritable_output_folder(tmp_path, small_rig_json, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder should be")
    _fails_cleanly(capsys, ["collect", "--out", str(blocker / "d"), "--poses", "2", "--rig", str(small_rig_json)],
                   "cannot create output folder")
    _fails_cleanly(capsys, ["collect", "--out", "/proc/selfmodel-test", "--poses", "2", "--rig", str(small_rig_json)],
                   "cannot create output folder")
    assert blocker.read_text() == "a file where a folder should be"


def test_unreadable_rig_and_truncated_dataset(tmp_path, small_rig_json, capsys):
    bad = tmp_path / "bad_rig.json"
    bad.write_text('{"cameras": [')
    _fails_cleanly(capsys, ["collect", "--out", str(tmp_path / "o"), "--rig", str(bad)], "cannot read rig")
    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "3", "--rig", str(small_rig_json), "--quiet"]) == 0
    shard = next((out / "shards").iterdir())
    f = shard / "n_voxels.npy"
    f.write_bytes(f.read_bytes()[:-4])
    _fails_cleanly(capsys, ["info", "--data", str(out)], "truncated")
    _fails_cleanly(capsys, ["info", "--data", str(tmp_path / "none")], "dataset not found")


def test_bad_numbers(tmp_path, capsys):
    _fails_cleanly(capsys, ["collect", "--out", str(tmp_path / "o"), "--poses", "0"], "at least 1")
    _fails_cleanly(capsys, ["collect", "--out", str(tmp_path / "o2"), "--workers", "0"], "at least 1")
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_empty_cloud_is_refused():
    from selfmodel.collect.fusion import fuse_clouds
    from selfmodel.collect.rig import FusionConfig
    from selfmodel.errors import SelfModelError

    rng = np.random.default_rng(0)
    with pytest.raises(SelfModelError, match="empty or all NaN"):
        fuse_clouds(np.full((10, 3), np.nan), None, (-1, -1, 0), (1, 1, 1), FusionConfig(), rng)
    with pytest.raises(SelfModelError, match="empty or all NaN"):
        fuse_clouds(np.zeros((0, 3)), None, (-1, -1, 0), (1, 1, 1), FusionConfig(), rng)


# ----------------------------------------------------------------------------------------
# bad inputs of the code review (one line, non-zero, nothing lost), in its order
# ----------------------------------------------------------------------------------------
def _copy_run(run, tmp_path):
    import shutil

    return Path(shutil.copytree(run, tmp_path / "run"))


def _box_arm_args(tmp_path):
    from conftest import BOX_ARM_URDF

    urdf = tmp_path / "box_arm.urdf"
    urdf.write_text(BOX_ARM_URDF)
    return ["--robot", str(urdf), "--joints", "turn", "--ee-link", "arm"]


def test_nan_joints_are_refused_by_train_and_leave_no_run(box_arm_dataset, tmp_path, capsys):
    """Review 1: a NaN joint angle in one shard trained an all-NaN model with exit 0."""
    import shutil

    data = Path(shutil.copytree(box_arm_dataset, tmp_path / "data"))
    f = sorted((data / "shards").iterdir())[1] / "joints_rad.npy"
    q = np.load(f)
    q[0, 0] = np.nan
    np.save(f, q)
    for preset in ("paper", "fast"):
        _fails_cleanly(capsys, ["train", "--data", str(data), "--out", str(tmp_path / "r"), "--preset", preset,
                                "--steps", "1", "--quiet"], "pose 10 contain NaN or infinity")
    assert not (tmp_path / "r").exists()


def test_nan_joints_are_refused_by_queries(box_arm_run):
    """Review 1, query side: SelfModel.sdf, mesh and features refuse NaN and infinity."""
    from selfmodel.errors import SelfModelError
    from selfmodel.query.learned import LearnedSelfModel

    m = LearnedSelfModel.load(box_arm_run)
    for call in (lambda: m.sdf(np.zeros((2, 3)), [np.nan]), lambda: m.sdf(np.full((2, 3), np.inf), [0.0]),
                 lambda: m.mesh([np.nan]), lambda: m.kinematic_features([np.inf])):
        with pytest.raises(SelfModelError, match="NaN or infinity"):
            call()


# Review 2 (full disk) and 3 (datasets verified on open, checksums): tests/data/test_dataset.py;
# review 4 (ingest paths outside --src): tests/data/test_ingest.py.


def test_joints_outside_the_limits_are_refused(box_arm_run, tmp_path, capsys):
    """Review 5: interpolate accepted --to=9,9,9,9; render --q / --to take the same check."""
    out = tmp_path / "interp"
    msg = "joint turn = 2.0000 rad is outside its limits [-1.5000, 1.5000] rad"
    _fails_cleanly(capsys, ["interpolate", "--run", str(box_arm_run), "--from=0", "--to=2", "--poses", "2",
                            "--out", str(out)], f"--to: {msg}")
    _fails_cleanly(capsys, ["render", "--run", str(box_arm_run), "--q=2", "--out", str(out)], f"--q: {msg}")
    _fails_cleanly(capsys, ["render", "--run", str(box_arm_run), "--q=0", "--to=-2", "--out", str(out)],
                   "--to: joint turn = -2.0000 rad is outside")
    assert not out.exists()


def test_figures_and_report_refuse_a_malformed_run_json(box_arm_run, tmp_path, capsys):
    """Review 6: report wrote report.html into a run whose run.json was cut short."""
    run = _copy_run(box_arm_run, tmp_path)
    (run / "run.json").write_text('{"format": "selfm')
    before = sorted(p.name for p in run.iterdir())
    _fails_cleanly(capsys, ["report", "--run", str(run), "--no-renders"], "cannot read")
    _fails_cleanly(capsys, ["figures", "--run", str(run)], "cannot read")
    _fails_cleanly(capsys, ["report", "--run", str(tmp_path)], "cannot read")  # a folder of runs
    _fails_cleanly(capsys, ["eval", "--run", str(run)], "cannot read")  # refused the same way
    assert sorted(p.name for p in run.iterdir()) == before and not (tmp_path / "report.html").exists()


def test_export_ply_refuses_a_negative_pose(tmp_path, small_rig_json, capsys):
    """Review 7: --pose -1 wrote the last pose."""
    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "2", "--rig", str(small_rig_json), "--quiet"]) == 0
    _fails_cleanly(capsys, ["export-ply", "--data", str(out), "--pose", "-1", "--out", str(tmp_path / "p.ply")],
                   "--pose must be a pose index >= 0; got -1")
    assert not (tmp_path / "p.ply").exists()


def test_render_writes_into_the_run_folder(box_arm_run, tmp_path, monkeypatch, capsys):
    """Review 8: render wrote ./renders in the current directory."""
    run = _copy_run(box_arm_run, tmp_path)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    assert main(["render", "--run", str(run), "--pose", "0", "--views", "front", "--size", "64", "48",
                 "--resolution", "24"]) == 0
    assert (run / "renders" / "belief_vs_true.png").is_file()
    assert not any(cwd.iterdir())
    _fails_cleanly(capsys, ["render", "--run", str(run), "--pose", "0"], "output file exists")


@pytest.mark.parametrize(
    "argv, says, help_of",
    [
        (["collect", "--out", "o", "--poses", "abc"], "error parsing --poses: invalid literal for int()", "collect"),
        (["collect", "--poses", "abc"], "missing from selfmodel collect: --out PATH", "collect"),
        (["eval", "--split", "nosuch", "--run", "r"], "invalid choice 'nosuch' for argument '--split'", "eval"),
        (["task", "nosuch", "--run", "r"], "invalid choice 'nosuch' for argument 'kind'", "task"),
        (["collect", "--out", "o", "--bogus", "1"], "unrecognized options: --bogus, 1", "collect"),
        (["render", "--run", "r", "--size", "1"], "missing value for argument '--size'", "render"),
        (["nosuch"], "unrecognized options: nosuch; Available subcommands: robots, collect", None),
        ([], "missing subcommand: Expected one of {robots,", None),
    ],
)
@pytest.mark.parametrize("stdout_encoding", ["utf-8", "ascii"])  # tyro draws UTF-8 borders only for a utf-8 stdout
def test_argument_errors_are_one_line(argv, says, help_of, stdout_encoding, tmp_path, monkeypatch, capsys):
    """Review 9: the parser printed a box of 6-9 lines."""
    import io
    import sys

    monkeypatch.setattr(sys, "stdout", io.TextIOWrapper(io.BytesIO(), encoding=stdout_encoding))
    monkeypatch.chdir(tmp_path)
    err = _fails_cleanly(capsys, argv, says)
    assert err.endswith(f"(see selfmodel {help_of} --help)" if help_of else "(see selfmodel --help)"), err
    assert main(argv) == 2
    assert not any(tmp_path.iterdir())


def test_eval_poses_must_be_positive(box_arm_run, capsys):
    """Review 10: --poses 0 said the split was empty."""
    _fails_cleanly(capsys, ["eval", "--run", str(box_arm_run), "--poses", "0"], "--poses must be at least 1; got 0")


def test_a_train_that_fails_early_leaves_nothing_behind(tmp_path, capsys):
    """Review 11: a train refused for too few poses left R/ behind, and the retry needed --overwrite."""
    data = tmp_path / "d"
    assert main(["collect", *_box_arm_args(tmp_path), "--out", str(data), "--poses", "5", "--points", "256",
                 "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "runs" / "r"
    for _ in range(2):  # the retry meets the same error, not "a run already exists"
        _fails_cleanly(capsys, ["train", "--data", str(data), "--out", str(out), "--steps", "2", "--quiet"], "too few poses")
        assert not (tmp_path / "runs").exists()
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")  # a folder the user made is kept, with what it held
    _fails_cleanly(capsys, ["train", "--data", str(data), "--out", str(out), "--steps", "2", "--quiet"],
                   "not a selfmodel run")
    (out / "notes.txt").unlink()
    _fails_cleanly(capsys, ["train", "--data", str(data), "--out", str(out), "--steps", "2", "--quiet"], "too few poses")
    assert out.is_dir() and not any(out.iterdir())


def test_view_warns_when_it_listens_beyond_this_machine(monkeypatch, capsys):
    """Review 12: --host 0.0.0.0 served on every interface with no warning."""
    from selfmodel.viz import viewer

    class Served:
        url, port = "http://0.0.0.0:8123/", 8123

        def stop(self):
            pass

    asked = []
    monkeypatch.setattr(viewer, "serve_run", lambda run, **kw: asked.append(kw) or Served())
    for host, warned in (("0.0.0.0", True), ("192.168.1.5", True), ("::1", False), ("localhost", False), (None, False)):
        argv = ["view", "--run", "r", "--seconds", "0"] + (["--host", host] if host else [])
        assert main(argv) == 0
        err = capsys.readouterr().err.strip().splitlines()
        if warned:
            assert len(err) == 1 and err[0].startswith(f"selfmodel: warning: the viewer listens on {host}"), err
            assert "port 8123" in err[0]
        else:
            assert err == []
    assert [kw["allow_remote"] for kw in asked] == [True, True, True, True, False]


def test_interpolate_writes_into_the_run_folder_by_default(box_arm_run, tmp_path, monkeypatch):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run)
    monkeypatch.chdir(tmp_path)
    assert main(["interpolate", "--run", str(run), "--from=0", "--to=1", "--poses", "2", "--resolution", "24",
                 "--quiet"]) == 0
    assert sorted(p.name for p in (run / "interpolation").iterdir()) == ["step_00.ply", "step_01.ply"]
    assert not (tmp_path / "interpolation").exists()
