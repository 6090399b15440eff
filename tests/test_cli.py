"""The command line: every subcommand's help, and bad input -> one line, non-zero, no traceback."""

import json

import numpy as np
import pytest

from selfmodel.cli import main
from selfmodel.robots.registry import ASSETS


def _fails_cleanly(capsys, argv, match):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("selfmodel: error:")
    assert match in err, err
    return err


@pytest.mark.parametrize("cmd", ["robots", "collect", "info", "export-ply", "demo"])
def test_every_subcommand_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    assert "usage" in capsys.readouterr().out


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
