"""daqctl's command-line habits: --config anywhere, help when a command is incomplete,
missing paths named as missing, colour only on a terminal, completion from the parser."""

from __future__ import annotations

import os
import pty
import re
import select
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import run_daqctl

ROOT = Path(__file__).resolve().parent.parent
ESC = "\x1b["


@pytest.fixture
def config(tmp_path, no_system_config) -> Path:
    """A configuration whose state directory holds one (empty) sessions directory."""
    (tmp_path / "state" / "sessions").mkdir(parents=True)
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "state"\nruntime_dir = "run"\n', encoding="utf-8")
    return cfg


def test_config_is_accepted_before_or_after_the_subcommand(capsys, config, monkeypatch):
    before = run_daqctl(capsys, "--config", config, "sessions", "list")
    after = run_daqctl(capsys, "sessions", "list", "--config", config)
    monkeypatch.setenv("DAQD_CONFIG", str(config))
    from_env = run_daqctl(capsys, "sessions", "list")
    expected = (0, f"no sessions in {config.parent / 'state' / 'sessions'}\n", "")
    assert before == after == from_env == expected


def test_config_after_a_nested_subcommand_is_the_one_used(capsys, config, tmp_path):
    code, _, err = run_daqctl(capsys, "--config", tmp_path / "other.toml", "record", "stop",
                              "--config", config)
    assert code == 1
    assert f"{config.parent / 'run'}" in err and "other.toml" not in err


def test_daqctl_alone_prints_the_help(capsys):
    code, out, err = run_daqctl(capsys)
    assert code == 0 and err == ""
    assert out.startswith("usage: daqctl")
    from daq.cli.main import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) <= set(re.findall(r"^    (\S+)", out, re.M))


def test_each_command_alone_parses_as_in_the_whole_parser():
    """``daqctl COMMAND`` builds only its module's parser (start-up): the table naming
    each module's commands is what they register, and every command's help, down to its
    subcommands, is the same either way."""
    import argparse
    import importlib

    from daq.cli.main import COMMAND_MODULES, build_parser, command_word, iter_parsers
    for module, names in COMMAND_MODULES.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        assert tuple(sub.choices) == names, module
    whole = {p.prog: p.format_help() for p in iter_parsers(build_parser())}
    for names in COMMAND_MODULES.values():
        for name in names:
            alone = {p.prog: p.format_help() for p in iter_parsers(build_parser(name))
                     if p.prog.split()[1:2] == [name]}
            assert alone and alone == {k: v for k, v in whole.items()
                                       if k.split()[1:2] == [name]}, name
    assert command_word(["--config", "x.toml", "status", "--json"]) == "status"
    assert command_word(["--config=x.toml", "-h"]) is None


def test_a_group_without_its_subcommand_prints_its_help_as_a_usage_error(capsys):
    code, out, err = run_daqctl(capsys, "sessions")
    assert code == 2 and out == ""
    assert err.startswith("usage: daqctl sessions") and "recover" in err


def test_a_missing_state_directory_is_named_as_missing(capsys, tmp_path, no_system_config):
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "nothing-here"\n', encoding="utf-8")
    code, out, err = run_daqctl(capsys, "sessions", "list", "--config", cfg)
    assert (code, out) == (1, "")
    assert err == (f"daqctl: state directory {tmp_path / 'nothing-here'} does not exist (paths "
                   f"from {cfg}; if daqd runs with another configuration, pass --config FILE "
                   "or set $DAQD_CONFIG)\n")
    code, _, err = run_daqctl(capsys, "sessions", "info", "latest", "--state-dir", tmp_path / "x")
    assert code == 1 and err == f"daqctl: state directory {tmp_path / 'x'} does not exist " \
                                "(given by --state-dir)\n"


@pytest.mark.parametrize("command", [("calib", "list"), ("calib", "show")])
def test_the_calibration_store_of_a_missing_state_directory_is_named_as_missing(
        capsys, tmp_path, no_system_config, command):
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "nothing-here"\n', encoding="utf-8")
    code, out, err = run_daqctl(capsys, *command, "--config", cfg)
    assert (code, out) == (1, "")
    assert err.startswith(f"daqctl: state directory {tmp_path / 'nothing-here'} does not "
                          f"exist (paths from {cfg};")


def test_without_a_configuration_the_hint_says_the_defaults_were_used(no_system_config):
    import argparse

    from daq.cli.commands import config_hint
    from daq.config import DEFAULT_CONFIG
    assert config_hint(argparse.Namespace(config=None)) == (
        f"default paths: there is no {DEFAULT_CONFIG}; if daqd runs with another "
        "configuration, pass --config FILE or set $DAQD_CONFIG")


def test_a_socket_nobody_serves_is_named(capsys, config):
    (config.parent / "run").mkdir()
    code, _, err = run_daqctl(capsys, "--config", config, "reload")
    assert code == 1
    assert err.startswith(f"daqctl: daqd is not running: no control socket at "
                          f"{config.parent / 'run' / 'daqd.sock'} (paths from {config};")


def test_every_daqctl_command_the_example_configuration_names_exists():
    text = (ROOT / "examples" / "daqd.toml").read_text(encoding="utf-8")
    named = re.findall(r"'(daqctl [^']+)'", text)
    assert named, "the example names no daqctl command"
    from daq.cli.main import build_parser
    for line in named:
        words = shlex.split(line)[1:]
        with pytest.raises(SystemExit) as e:                 # --help exits 0 when it parses
            build_parser().parse_args([*words, "--help"])
        assert e.value.code == 0, line


# -- colour --------------------------------------------------------------------------

def _daqctl_on_a_pty(args: list[str], env: dict[str, str]) -> tuple[int, str]:
    """Run daqctl with its stderr on a pseudo-terminal: (exit code, what the terminal got)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "daq.cli", *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=slave, env=env, cwd=ROOT)
    os.close(slave)
    got = b""
    while True:
        r, _, _ = select.select([master], [], [], 30)
        if not r:
            break
        try:
            chunk = os.read(master, 4096)
        except OSError:                                     # EIO: the child closed it
            break
        if not chunk:
            break
        got += chunk
    os.close(master)
    return proc.wait(30), got.decode()


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NO_COLOR", "DAQD_CONFIG")}
    env["TERM"] = "xterm"
    env.update(extra)
    return env


def test_a_refusal_is_coloured_on_a_terminal_only(tmp_path):
    missing = str(tmp_path / "missing.toml")
    code, tty = _daqctl_on_a_pty(["status", "--config", missing], _env())
    assert code == 1
    assert f"{ESC}1;31mdaqctl: {missing}: cannot read configuration" in tty
    code, tty = _daqctl_on_a_pty(["status", "--config", missing], _env(NO_COLOR="1"))
    assert code == 1 and ESC not in tty and f"daqctl: {missing}: cannot read" in tty
    piped = subprocess.run([sys.executable, "-m", "daq.cli", "status", "--config", missing],
                           capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=60)
    assert piped.returncode == 1 and ESC not in piped.stderr
    assert piped.stderr.startswith(f"daqctl: {missing}: cannot read configuration")


def test_a_usage_error_is_coloured_on_a_terminal(tmp_path):
    code, tty = _daqctl_on_a_pty(["tail", "--interval", "-1"], _env())
    assert code == 2 and f"{ESC}1;31mdaqctl tail: error: argument --interval" in tty


def test_a_warning_is_coloured_on_a_terminal(tmp_path):
    """A truncated recording is read up to the cut, with a warning (yellow on a tty)."""
    from calib.model import default_model
    from calib.simulate import simulate
    from daq.rawfile import write_mcap
    s = simulate(default_model(), 20.0, seed=5)
    whole = tmp_path / "s.mcap"
    write_mcap(whole, s.t_s, s.counts, start_ns=1_765_000_000_000_000_000)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    code, tty = _daqctl_on_a_pty(["calib", "identifiability", "--from", str(cut)], _env())
    assert code == 0, tty
    assert f"{ESC}33mdaqctl: warning: {cut}: MCAP truncated at byte" in tty


def test_colour_module_decides_per_stream(monkeypatch):
    from daq.cli import colour

    class Tty:
        def isatty(self) -> bool:
            return True

    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm")
    assert colour.paint("x", "warning", Tty()) == f"{ESC}33mx{ESC}0m"  # type: ignore[arg-type]
    monkeypatch.setenv("NO_COLOR", "")                # empty: not set (no-color.org)
    assert colour.enabled(Tty())                      # type: ignore[arg-type]
    monkeypatch.setenv("NO_COLOR", "yes")
    assert colour.paint("x", "warning", Tty()) == "x"  # type: ignore[arg-type]
    monkeypatch.delenv("NO_COLOR")
    monkeypatch.setenv("TERM", "dumb")
    assert not colour.enabled(Tty())                  # type: ignore[arg-type]


# -- completion ----------------------------------------------------------------------

def _complete_bash(script: Path, line: str) -> list[str]:
    """What bash completes for ``line`` (ending in the word being completed) with the
    daqctl completion script loaded."""
    words = shlex.split(line) + ([""] if line.endswith(" ") else [])
    prog = (f"source {shlex.quote(str(script))}\n"
            f"COMP_WORDS=({' '.join(shlex.quote(w) for w in words)})\n"
            f"COMP_CWORD={len(words) - 1}\nCOMP_LINE={shlex.quote(line)}\n"
            f"COMP_POINT={len(line)}\n"
            f"_shtab_daqctl daqctl {shlex.quote(words[-1])} {shlex.quote(words[-2])}\n"
            'printf "%s\\n" "${COMPREPLY[@]}"\n')
    r = subprocess.run(["bash", "--norc", "--noprofile"], input=prog, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


def test_bash_completion_completes_commands_and_options(capsys, tmp_path):
    code, out, _ = run_daqctl(capsys, "completion", "bash")
    assert code == 0
    script = tmp_path / "daqctl.bash"
    script.write_text(out, encoding="utf-8")
    assert _complete_bash(script, "daqctl st") == ["status"]
    assert set(_complete_bash(script, "daqctl sessions ")) == {"list", "info", "export",
                                                                "recover"}
    assert "--duration" in _complete_bash(script, "daqctl record start --")
    assert _complete_bash(script, "daqctl completion f") == ["fish"]


@pytest.mark.parametrize("shell", ["zsh", "fish"])
def test_zsh_and_fish_scripts_cover_every_subcommand(capsys, shell):
    code, out, _ = run_daqctl(capsys, "completion", shell)
    assert code == 0
    from daq.cli.main import build_parser, iter_parsers
    for p in iter_parsers(build_parser()):
        for a in p._actions:
            for name in getattr(a, "choices", None) or ():
                if isinstance(a.choices, dict):                 # a subcommand
                    assert name in out, (shell, name)
            for opt in a.option_strings:
                if opt.startswith("--"):                       # fish spells it -l name
                    assert opt.removeprefix("--" if shell == "fish" else "") in out, \
                        (shell, opt)


def test_completion_refuses_an_unknown_shell(capsys):
    code, _, err = run_daqctl_exit(capsys, "completion", "powershell")
    assert code == 2 and "invalid choice: 'powershell'" in err


def run_daqctl_exit(capsys, *argv) -> tuple[int, str, str]:
    """``run_daqctl`` for a usage error, which argparse ends with SystemExit."""
    with pytest.raises(SystemExit) as e:
        run_daqctl(capsys, *argv)
    out, err = capsys.readouterr()
    return int(e.value.code or 0), out, err


def test_the_version_has_one_source_and_costs_no_metadata_scan():
    """pyproject.toml reads the version from calib.__version__; daqctl's start-up (and the
    store's provenance) never imports importlib.metadata (about 0.1 s, an email parser)."""
    import subprocess
    import sys
    from importlib.metadata import version

    import calib
    import daq
    assert version("shoulder-daq") == calib.__version__ == daq.__version__
    code = ("import sys, daq.cli.main, calib.store; "
            "print(calib.store._software_version()); "
            "print('importlib.metadata' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[:2] == [f"shoulder-daq {calib.__version__}", "False"]


@pytest.mark.parametrize("argv, near", [(["stauts"], "'status'"),
                                        (["calib", "shwo"], "'show'"),
                                        (["sessions", "lst"], "'list'"),
                                        (["recalibrate", "--method", "mll"], "'ml'")])
def test_a_mistyped_command_or_choice_gets_did_you_mean(capsys, argv, near):
    code, _, err = run_daqctl_exit(capsys, *argv)
    assert code == 2 and err.strip().splitlines()[-1].endswith(f"; did you mean {near}?"), err


def test_nothing_near_a_mistyped_command_suggests_nothing(capsys):
    code, _, err = run_daqctl_exit(capsys, "zzzzz")
    assert code == 2 and "invalid choice: 'zzzzz'" in err and "did you mean" not in err


@pytest.mark.parametrize("shell", ["bash", "zsh", "fish"])
def test_the_completion_script_says_how_to_install_it_as_the_readme_does(capsys, shell):
    from daq.cli.commands.completion import INSTALL
    command, note = INSTALL[shell]
    code, out, _ = run_daqctl(capsys, "completion", shell)
    header = [ln for ln in out.splitlines()[:8] if ln.startswith("#")]
    assert f"#   {command}" in header and not any("Copy this" in ln for ln in header)
    readme = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    line = next((ln for ln in readme if ln.startswith(command + " ")), None)
    assert line is not None and note in line, (shell, command)


def test_no_help_prints_a_doubled_percent_sign(capsys):
    from daq.cli.main import build_parser, iter_parsers
    for p in iter_parsers(build_parser()):
        text = p.format_help()
        assert "%%" not in text, p.prog
