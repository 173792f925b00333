"""The CLI's one-line errors: any OSError names its path, --out is checked before the work."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from workbench import cli

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize(
    "exc, expected",
    [
        (PermissionError(13, "Permission denied", "/data/run1"), "PermissionError: /data/run1: "),
        (IsADirectoryError(21, "Is a directory", "out.csv"), "IsADirectoryError: out.csv: Is a"),
        (OSError(28, "No space left on device", "/mnt/x/f.png"), "OSError: /mnt/x/f.png: No space"),
        (
            FileExistsError(17, "File exists", "a", None, "b"),
            "FileExistsError: a -> b: File exists",
        ),
    ],
)
def test_any_oserror_is_one_line_naming_the_path(monkeypatch, capsys, exc, expected):
    def boom(args: argparse.Namespace) -> int:
        raise exc

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser, boom), raising=True)
    assert cli.main(["markers", "--out", "x"]) == 2
    line = _one_line(capsys)
    assert line.startswith("workbench markers: ") and expected in line, line


def _with_func(parser, func):
    parse = parser.parse_args

    def parse_args(argv=None):
        ns = parse(argv)
        ns.func = func
        return ns

    parser.parse_args = parse_args
    return parser


def test_multi_line_messages_become_one_line(monkeypatch, capsys):
    from workbench.errors import SceneError

    def boom(args):
        raise SceneError("scene.toml: bad\n  value here")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser, boom))
    assert cli.main(["markers", "--out", "x"]) == 2
    assert _one_line(capsys) == "workbench markers: SceneError: scene.toml: bad value here"


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_out_naming_an_existing_file_is_refused_before_the_work(tmp_path, capsys, command):
    f = tmp_path / "results"
    f.write_text("mine")
    scene = SCENES / ("cylinder_rotate.toml" if command == "run" else "noise_sweep.toml")
    assert cli.main([command, str(scene), "--out", str(f)]) == 2
    line = _one_line(capsys)
    assert f"--out {f}: expected a folder to write into" in line and "existing file" in line
    assert f.read_text() == "mine"
    assert cli.main([command, str(scene), "--out", str(f / "sub")]) == 2
    assert f"parent {f} that is an existing file" in _one_line(capsys)


def test_header_only_contacts_is_one_clear_error(tmp_path, capsys):
    from workbench.session import synthetic_episode, write_session

    d = write_session(synthetic_episode(duration_s=0.2), tmp_path / "s")
    c = Path(d) / "contacts.csv"
    c.write_text(c.read_text().splitlines()[0] + "\n")
    assert cli.main(["replay", str(d), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert f"{c}: expected at least one contact, got no rows after the header" in line
