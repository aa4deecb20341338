"""A COMBOU_HOME that cannot be used is one line on stderr and exit code 2 for every command, `--help`
and `--version` included when the home was set by hand, with nothing written anywhere; with the
default home `--help` and `--version` need none at all, and importing the package creates nothing (no
./.combou in the folder a command runs from). Each case runs the installed
`combou` entry point in a fresh process, as a user's shell does."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import combou_core
from test_signals import ROOT, child_env

COMBOU = Path(sys.executable).parent / "combou"
COMMANDS = {"data list": ["data", "list"], "run": ["run", "--env", "hopper", "--variant", "b1", "--quiet"]}


def _combou(argv, home: Path, cwd: Path, wrap: list[str] = (), **popen) -> subprocess.CompletedProcess:
    env = child_env(home, PYTHONPATH=str(ROOT))  # the tree under test, whatever the entry point's install
    return subprocess.run([*wrap, str(COMBOU), *argv], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=120, **popen)


def _tree(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


def _assert_one_line_exit_2(out: subprocess.CompletedProcess, home: Path, why: str) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert out.stdout == ""
    err = out.stderr.strip()
    assert err.startswith(f"error: COMBOU_HOME {home}") and "\n" not in err, err
    assert why in err and "set COMBOU_HOME to a directory you can write" in err, err


def _assert_help_works(home: Path, cwd: Path, **kw) -> None:
    """With the bad home set by hand, `--help` and `--version` say so in the same one line."""
    for argv in (["--help"], ["--version"]):
        _assert_one_line_exit_2(_combou(argv, home, cwd, **kw), home, "")


@pytest.fixture
def cwd(tmp_path):
    d = tmp_path / "cwd"
    d.mkdir()
    yield d
    assert _tree(d) == []  # no ./.combou (nor anything else) where the commands ran


@pytest.mark.parametrize("command", COMMANDS)
def test_a_home_whose_parent_is_missing(command, tmp_path, cwd):
    home = tmp_path / "missing" / "home"
    _assert_one_line_exit_2(_combou(COMMANDS[command], home, cwd), home, f"its parent {home.parent} does not exist")
    _assert_help_works(home, cwd)
    assert not home.parent.exists()


@pytest.mark.parametrize("command", COMMANDS)
def test_a_home_that_is_a_file(command, tmp_path, cwd):
    home = tmp_path / "file"
    home.write_text("mine\n")
    _assert_one_line_exit_2(_combou(COMMANDS[command], home, cwd), home, "is not a directory")
    _assert_help_works(home, cwd)
    assert home.read_text() == "mine\n"


@pytest.mark.parametrize("command", COMMANDS)
def test_a_home_in_proc(command, tmp_path, cwd):
    """/proc/x: the issue's first example, a directory no file can be made in."""
    home = Path("/proc/x")
    _assert_one_line_exit_2(_combou(COMMANDS[command], home, cwd), home, "cannot be written (/proc: ")
    _assert_help_works(home, cwd)


def _read_only_mount(d: Path) -> list[str]:
    """A command prefix that runs its command with `d` bind-mounted read-only in a mount namespace of
    its own (util-linux `unshare`); skips where this machine does not allow one."""
    probe = ["unshare", "-m", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"', str(d)]
    if not shutil.which("unshare"):
        pytest.skip("no unshare(1) here for a read-only mount")
    ok = subprocess.run([*probe, "sh", "-c", f"! touch {d}/probe 2>/dev/null"], capture_output=True)
    if ok.returncode != 0:
        pytest.skip(f"no read-only bind mount here: {ok.stderr.decode(errors='replace').strip()[:200]}")
    return probe


@pytest.mark.parametrize("command", COMMANDS)
def test_a_home_on_a_read_only_mount(command, tmp_path, cwd):
    ro = tmp_path / "ro"
    ro.mkdir()
    wrap = _read_only_mount(ro)
    home = ro / "home"
    _assert_one_line_exit_2(_combou(COMMANDS[command], home, cwd, wrap), home, "Read-only file system")
    _assert_help_works(home, cwd, wrap=wrap)
    assert _tree(ro) == []


def _without_root_override() -> list[str]:
    """A command prefix under which root, too, is refused a directory it may not write (util-linux
    `setpriv` drops CAP_DAC_OVERRIDE); none needed for another user."""
    if os.geteuid() != 0:
        return []
    if not shutil.which("setpriv"):
        pytest.skip("root without setpriv(1): no way to be refused a write here")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--"]


@pytest.mark.parametrize("command", COMMANDS)
def test_a_home_where_permission_is_denied(command, tmp_path, cwd):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    home = locked / "home"
    wrap = _without_root_override()
    try:
        _assert_one_line_exit_2(_combou(COMMANDS[command], home, cwd, wrap), home, "Permission denied")
        _assert_help_works(home, cwd, wrap=wrap)
        assert _tree(locked) == []
    finally:
        locked.chmod(0o755)


def test_help_and_version_create_nothing_in_a_fresh_folder(tmp_path, cwd):
    """The default home (./.combou) is not made by `--help`, `--version` or `grid --help`."""
    env = child_env(tmp_path, PYTHONPATH=str(ROOT))
    env.pop("COMBOU_HOME")
    for argv in (["--help"], ["grid", "--help"], ["--version"]):
        out = subprocess.run([str(COMBOU), *argv], env=env, cwd=cwd, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and out.stderr == "", out.stderr[-2000:]
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert out.stdout == f"combou {version}\n" and combou_core.__version__ == version


def test_grid_help_shows_its_defaults(tmp_path, cwd):
    out = _combou(["grid", "--help"], tmp_path / "home", cwd)
    text = " ".join(out.stdout.split())  # argparse wraps lines
    assert out.returncode == 0
    for shown in ("(default: smoke)", "(default: hopper)", "(default: all)", "(default: 0)", "(default: local)"):
        assert shown in text, (shown, out.stdout)
    assert "seeds, one run per seed" in text and "envs: hopper, walker2d" in text


def test_evaluate_render_and_ui_state_one_rule_for_the_default_grid(tmp_path, cwd):
    for command in ("evaluate", "render", "ui"):
        out = _combou([command, "--help"], tmp_path / "home", cwd)
        assert out.returncode == 0 and "(default: the grid launched last)" in " ".join(out.stdout.split()), out.stdout


def test_every_option_of_every_command_has_help():
    import argparse

    from flows.cli import build_parser

    missing, seen = [], 0

    def walk(parser, path):
        nonlocal seen
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif not isinstance(action, argparse._HelpAction):
                seen += 1
                if not action.help:
                    missing.append(f"{' '.join(path)} {'/'.join(action.option_strings) or action.dest}")

    walk(build_parser(), ["combou"])
    assert seen > 80 and missing == []
