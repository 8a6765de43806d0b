from typer.testing import CliRunner

from gscd.scene.cli import app


def test_synth_command(tmp_path):
    r = CliRunner().invoke(app, ["synth", "s1", "--out", str(tmp_path), "--seed", "5", "--views-pre", "2",
                                 "--views-post", "2", "--size", "48x36", "--scenario", "swap"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "s1/transforms.json").is_file() and (tmp_path / "s1/masks_gt/frame_00001.png").is_file()


def test_synth_command_bad_input(tmp_path):
    r = CliRunner().invoke(app, ["synth", "s2", "--out", str(tmp_path), "--scenario", "nope"])
    assert r.exit_code == 2 and "scenario" in r.output
    r = CliRunner().invoke(app, ["synth", "s3", "--out", str(tmp_path), "--size", "big"])
    assert r.exit_code == 2 and "WIDTHxHEIGHT" in r.output
