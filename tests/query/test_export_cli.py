"""`selfmodel structure`, `export-urdf` and `export-mesh`: what they print and write, and bad
input as one line, a non-zero exit and nothing on disk lost."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from selfmodel.cli import main
from selfmodel.model.structure import JointStructure, KinematicStructure
from selfmodel.query.learned import LearnedSelfModel
from conftest import fails_cleanly as _fails_cleanly




@pytest.fixture(scope="module")
def paper_run(box_arm_dataset, tmp_path_factory):
    """A paper-preset run of two steps (its network has no parts or joints)."""
    from selfmodel.train import preset_config, train

    cfg = preset_config("paper", steps=2, poses_per_step=4, points_per_pose=256, val_poses=1, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1)
    return train(box_arm_dataset, tmp_path_factory.mktemp("paper") / "p", cfg, progress=False)


def test_structure_prints_the_tree_and_its_json_round_trips(box_arm_run, capsys):
    s = LearnedSelfModel.load(box_arm_run).structure()
    assert main(["structure", "--run", str(box_arm_run)]) == 0
    out = capsys.readouterr().out
    assert out == s.text() + "\n" and out.startswith("base\n") and "turn: revolute" in out
    assert main(["structure", "--run", str(box_arm_run), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d == s.to_dict()
    back = KinematicStructure(tuple(JointStructure(**{**j, "axis": tuple(j["axis"]), "point_m": tuple(j["point_m"])})
                                    for j in d["joints"]))
    assert back.to_dict() == d and back.order() == s.order()
    for a, b in zip(back.joints, s.joints):
        assert (a.name, a.parent, a.kind, a.lower, a.upper, a.observed) == (b.name, b.parent, b.kind, b.lower, b.upper,
                                                                             b.observed)
        np.testing.assert_allclose(a.axis, b.axis, atol=1e-6)
        np.testing.assert_allclose(a.point_m, b.point_m, atol=1e-6)


def test_export_urdf_writes_and_refuses_to_overwrite(box_arm_run, tmp_path, capsys):
    out = tmp_path / "urdf"
    argv = ["export-urdf", "--run", str(box_arm_run), "--out", str(out), "--resolution", "24", "--quiet"]
    assert main(argv) == 0
    io = capsys.readouterr()
    assert io.out.strip() == f"wrote {out / 'box_arm_learned.urdf'} (2 links, " + io.out.split("(2 links, ")[1].strip()
    assert io.err == ""  # a healthy run: no warning
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert sorted(p.relative_to(out).as_posix() for p in files) == ["box_arm_learned.urdf", "meshes/part_0.stl",
                                                                  "meshes/part_1.stl"]
    _fails_cleanly(capsys, argv, "output file exists:")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files
    assert main([*argv, "--overwrite", "--resolution", "32"]) == 0
    _fails_cleanly(capsys, [*argv[:-3], "--resolution", "4"], "--resolution must be at least 8; got 4")


def test_a_gain_that_a_urdf_cannot_say_is_one_warning_line(box_arm_run, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    run = Path(shutil.copytree(box_arm_run, tmp_path / "run"))
    w = load_file(run / "weights.safetensors")
    w["chain.angle_gain"][:] = 0.5
    save_file(w, run / "weights.safetensors")
    assert main(["export-urdf", "--run", str(run), "--out", str(tmp_path / "o"), "--resolution", "16", "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("selfmodel: warning:") and "turn moves by 0.5 * q" in err[0]


def test_a_paper_run_has_no_structure_to_print_or_export(paper_run, tmp_path, capsys):
    _fails_cleanly(capsys, ["structure", "--run", str(paper_run)], "a paper-preset model has no parts or joints")
    _fails_cleanly(capsys, ["structure", "--run", str(paper_run), "--json"], "paper-preset model has no parts")
    _fails_cleanly(capsys, ["export-urdf", "--run", str(paper_run), "--out", str(tmp_path / "o")],
                   "a paper-preset model has no parts or joints")
    assert not (tmp_path / "o").exists()


def test_export_mesh_writes_the_belief_and_the_oracle(box_arm_run, tmp_path, capsys):
    model = LearnedSelfModel.load(box_arm_run)
    out = tmp_path / "b.glb"
    assert main(["export-mesh", "--run", str(box_arm_run), "--q", "-0.7", "--out", str(out), "--resolution", "24"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {out} (belief, ")
    m = trimesh.load(out, force="mesh", process=False)
    assert len(m.faces) == len(model.mesh([-0.7], resolution=24).faces) and m.volume > 0
    oracle = tmp_path / "o.ply"
    assert main(["export-mesh", "--run", str(box_arm_run), "--q", "-0.7", "--out", str(oracle), "--oracle",
                 "--resolution", "24"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {oracle} (oracle, ")
    o = trimesh.load(oracle, force="mesh", process=False)  # as written, vertices not merged
    assert o.is_watertight and o.volume > 0
    # the true box arm at -0.7 rad: its arm's far end (0.3 m out, 0.12 + 0.05 m up) is on the oracle's surface
    tip = np.array([0.3 * np.cos(-0.7), 0.3 * np.sin(-0.7), 0.17])
    assert np.min(np.linalg.norm(o.vertices - tip, axis=1)) < 0.03


def test_export_mesh_refuses_bad_input(box_arm_run, tmp_path, capsys):
    run = str(box_arm_run)
    kept = tmp_path / "kept.ply"
    kept.write_bytes(b"not mine")
    for argv, says in (
            (["--q", "0.1", "--out", str(tmp_path / "m.stl")], "--out must end in .glb, .ply, .obj; got 'm.stl'"),
            (["--q", "0.1", "0.2", "--out", str(tmp_path / "m.ply")], "--q needs 1 joint values (radians); got 2"),
            (["--q", "1.6", "--out", str(tmp_path / "m.ply")],
             "--q: joint turn = 1.6000 rad is outside its limits [-1.5000, 1.5000] rad"),
            (["--q", "0.1", "--out", str(kept)], f"output file exists: {kept} (use --overwrite to replace it)"),
            (["--q", "0.1", "--out", str(tmp_path / "m.ply"), "--resolution", "2"], "--resolution must be at least 8"),
            (["--q", "0.1", "--out", str(tmp_path / "no" / "m.ply"), "--resolution", "8"], "folder does not exist")):
        _fails_cleanly(capsys, ["export-mesh", "--run", run, *argv], says)
    assert kept.read_bytes() == b"not mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.ply"]
