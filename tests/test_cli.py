"""The command line: help lists every command, bad input gives one clear line and exit code 2."""

import pytest

from fastv2c import cli
from fastv2c.cli.demo import DEFAULT_CHECKPOINT


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["frobnicate"])
    assert exc.value.code == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["predict", str(DEFAULT_CHECKPOINT), "/nonexistent/000000_depth.bin"], "depth file not found"),
    (["evaluate", "/nonexistent/model.safetensors", "/nonexistent/store", "--test-subject", "3"], "does not exist"),
    (["preprocess", "/nonexistent/msra", "/tmp/never-written-store"], "does not exist"),
])
def test_bad_input_gives_one_line_and_exit_code_2(argv, message, capsys, monkeypatch):
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_truncated_depth_file_is_named(tmp_path, capsys):
    bad = tmp_path / "000000_depth.bin"
    bad.write_bytes(b"garbage!")
    assert cli.main(["predict", str(DEFAULT_CHECKPOINT), str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "truncated" in err
