"""How the ``ttsa3r`` CLI reports failures: a user error (UserError, a missing file, a bad checkpoint) is one line
``ttsa3r: error: ...`` with exit status 2; anything else is a bug: traceback, a "this is a bug" line, exit 1.

The failures are injected into ``convert`` (the cheapest command: no model is built)."""

import pytest

import ttsa3r_convert.converter
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.eval import cli as eval_cli


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "model.pth"
    path.write_bytes(b"placeholder: convert_checkpoint is replaced in these tests")
    return path


def _raising(exc):
    def convert_checkpoint(*args, **kwargs):
        raise exc

    return convert_checkpoint


def test_user_error_is_one_line_exit_2(monkeypatch, checkpoint, tmp_path, capsys):
    monkeypatch.setattr(
        ttsa3r_convert.converter, "convert_checkpoint", _raising(UserError("the input is wrong\n  here"))
    )
    assert main(["convert", str(checkpoint), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ttsa3r: error: the input is wrong here"]
    assert issubclass(UserError, ValueError)  # existing `except ValueError` callers keep catching it


@pytest.mark.parametrize(
    "exc", [ValueError("shapes (3,) and (4,) differ"), KeyError("pose"), TypeError("unsupported operand")]
)
def test_internal_error_shows_traceback_and_exit_1(monkeypatch, checkpoint, tmp_path, capsys, exc):
    monkeypatch.setattr(ttsa3r_convert.converter, "convert_checkpoint", _raising(exc))
    assert main(["convert", str(checkpoint), str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert type(exc).__name__ in err and "convert_checkpoint" in err  # where it happened
    last = err.strip().splitlines()[-1]
    assert last.startswith("ttsa3r: internal error:") and "this is a bug" in last and "convert" in last
    assert "ttsa3r: error:" not in err


def test_missing_file_stays_a_user_error(tmp_path, capsys):
    assert main(["convert", str(tmp_path / "absent.pth"), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error: checkpoint not found")


def test_eval_subcommand_passes_internal_errors_on(monkeypatch, capsys):
    # eval's own handler reports user errors in one line; a plain ValueError must reach the bug report.
    def broken_config(args):
        raise ValueError("internal slip")

    monkeypatch.setattr(eval_cli, "config_from_args", broken_config)
    assert main(["eval", "video_depth", "--dataset", "bonn", "--root", "nowhere", "--checkpoint", "x.pth"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal slip" in err and "this is a bug" in err

    def user_config(args):
        raise UserError("bad option")

    monkeypatch.setattr(eval_cli, "config_from_args", user_config)
    assert main(["eval", "video_depth", "--dataset", "bonn", "--root", "nowhere", "--checkpoint", "x.pth"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["ttsa3r: error: bad option"]
