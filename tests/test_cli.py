"""Every command has --help; the README's main job runs end to end."""

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from sidp_data.cli import app as data_app
from sidp_train.cli import app as train_app

runner = CliRunner()


@pytest.mark.parametrize("args", [[], ["synth"], ["import-episodes"], ["build-esdf"], ["sample-goals"], ["store"], ["store", "info"],
                                  ["preview"], ["demo"], ["run"]])
def test_data_help(args):
    res = runner.invoke(data_app, [*args, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage" in res.output


@pytest.mark.parametrize("args", [[], ["inspect"], ["run"], ["eval"], ["plan"]])
def test_train_help(args):
    res = runner.invoke(train_app, [*args, "--help"])
    assert res.exit_code == 0, res.output


def test_bad_option_is_exit_2(tmp_path):
    res = runner.invoke(data_app, ["synth", str(tmp_path / "x"), "--scenes", "0"])
    assert res.exit_code == 2
    assert "scenes must be >= 1" in res.output


def test_demo_end_to_end(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sidp_data.cli", "demo", str(tmp_path / "demo")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "2 scenes" in proc.stdout
    pics = sorted((tmp_path / "demo" / "previews").glob("*.png"))
    names = " ".join(p.name for p in pics)
    assert len(pics) == 6 and "_start.png" in names and "esdf_" in names and "_goals.png" in names
    assert all(p.stat().st_size > 10_000 for p in pics)
    proc = subprocess.run([sys.executable, "-m", "sidp_train.cli", "inspect", str(tmp_path / "demo" / "store")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "(8, 8, 3, 224, 224)" in proc.stdout
