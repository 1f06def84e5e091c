"""Every command: one list of them, --version on each, bash and zsh completion from the parsers."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from movexd import __version__
from movexd.completion import bash_script, tree, zsh_script
from movexd.programs import PROGRAMS

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_programs_are_the_console_scripts():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert list(PROGRAMS) == list(scripts)


@pytest.mark.parametrize("prog", list(PROGRAMS))
def test_version_on_every_installed_command(prog):
    exe = BIN / prog
    if not exe.exists():
        pytest.skip(f"{exe} not installed (make venv)")
    r = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout, r.stderr) == (0, f"{prog} {__version__}\n", "")


def test_check_config_has_version_too():
    r = subprocess.run([sys.executable, "-m", "movexd.cli", "check-config", "--version"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout == f"movexd {__version__}\n"


def test_tree_has_every_subcommand_and_option():
    t = tree()
    assert set(t["movexctl"].subcommands) >= {"status", "mode", "loa", "mass", "arm", "disarm",
                                              "clear", "faults", "calibrate", "test-torque",
                                              "monitor", "completion"}
    assert "check-config" in t["movexd"].subcommands
    assert set(t["movex-sim"].subcommands) == {"stm32", "imu"}
    assert set(t["movex-log"].subcommands) >= {"summary", "export", "plot"}
    assert set(t["movex-fit"].subcommands) >= {"fit", "cv", "evaluate", "plot"}
    assert set(t["movex-mip"].subcommands) >= {"decode", "info"}
    for prog, node in t.items():
        assert "--version" in {f for o in node.options for f in o.flags}, prog
    status = {f: o for o in t["movexctl"].subcommands["status"].options for f in o.flags}
    assert status["--interval"].takes_value and not status["--json"].takes_value
    assert "--bench-json" not in {f for o in t["movexd"].options for f in o.flags}  # hidden


def _bash(script: Path, *words: str) -> list[str]:
    """What bash completes for the last of ``words`` (the word under the cursor)."""
    quoted = " ".join("'" + w.replace("'", "'\\''") + "'" for w in words)
    cmd = (f"source {script}; COMP_WORDS=({quoted}); COMP_CWORD={len(words) - 1}; _movex; "
           'printf "%s\\n" "${COMPREPLY[@]}"')
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return [w for w in r.stdout.splitlines() if w]


@pytest.fixture(scope="module")
def scripts(tmp_path_factory):
    d = tmp_path_factory.mktemp("completion")
    (d / "movex.bash").write_text(bash_script())
    (d / "_movex").write_text(zsh_script())
    (d / "some-config.yaml").write_text("")
    return d


def test_bash_completion(scripts):
    b = scripts / "movex.bash"
    assert _bash(b, "movexctl", "mo") == ["mode", "monitor"]
    assert _bash(b, "movexctl", "mode", "") == ["off", "zero", "wop", "phi"]
    assert _bash(b, "movexctl", "--socket", "/tmp/x", "mode", "w") == ["wop"]
    assert _bash(b, "movexctl", "--timeout", "2", "test-torque", "") == ["left", "right"]
    assert _bash(b, "movexctl", "status", "--w") == ["--watch"]
    assert _bash(b, "movexctl", "completion", "") == ["bash", "zsh"]
    assert _bash(b, "movexd", "check-config", "--r") == ["--root"]
    assert _bash(b, "movexd", "--log-format", "") == ["console", "json"]
    assert _bash(b, "movexd", "--config", str(scripts / "some-")) == \
        [str(scripts / "some-config.yaml")]
    assert _bash(b, "movex-sim", "") == ["stm32", "imu"]
    assert "--inject" in _bash(b, "movex-sim", "stm32", "--in")
    assert _bash(b, "movex-log", "s") == ["summary"]
    assert _bash(b, "movex-fit", "cv", "--mode", "") == ["wop", "phi", "both"]
    assert _bash(b, "movex-mip", "info", "/dev/x", "--baud", "9")[0] == "9600"
    assert _bash(b, "movexctl", "--version", "") != []  # a flag: does not swallow a word


@pytest.mark.skipif(shutil.which("zsh") is None, reason="zsh not installed (apt-get install zsh)")
def test_zsh_completion(scripts, tmp_path):
    """The zsh script's driver with compsys's functions stubbed to print what they are given."""
    stub = tmp_path / "stub.zsh"
    stub.write_text(
        'compdef() { print -r -- "compdef $*" }\n'
        '_describe() { local -a a; a=("${(@P)4}"); print -rl -- "describe $3" "${a[@]}" }\n'
        'compadd() { shift; print -r -- "compadd $*" }\n'
        '_files() { print -r -- "files" }\n'
        'source "$1"; shift; words=("$@"); CURRENT=$#; _movex\n')

    def zsh(*words: str) -> list[str]:
        r = subprocess.run(["zsh", str(stub), str(scripts / "_movex"), *words],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        return r.stdout.splitlines()

    out = zsh("movexctl", "mo")
    assert out[0] == "compdef _movex " + " ".join(PROGRAMS)  # sourced: it registers itself
    assert "mode:set the mode: off, zero, wop, phi" in out and "describe command" in out
    assert zsh("movexctl", "--socket", "/x", "mode", "")[-1] == "compadd off zero wop phi"
    assert "--json:print the daemon's answer as JSON (one object a line)" in \
        zsh("movexctl", "faults", "--")
    assert zsh("movexd", "--config", "")[-1] == "files"
    assert zsh("movex-fit", "cv", "--mode", "")[-1] == "compadd wop phi both"
    r = subprocess.run(["zsh", "-n", str(scripts / "_movex")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_movexctl_prints_both_scripts(capsys):
    from movexd.ctl import main
    assert main(["completion", "zsh"]) == 0
    assert capsys.readouterr().out == zsh_script()
    assert main(["completion", "bash"]) == 0
    assert capsys.readouterr().out == bash_script()
    assert main(["completion", "fish"]) == 2
    assert "invalid choice: 'fish'" in capsys.readouterr().err


def test_completion_module_cli():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "movexd.completion", "commands"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and r.stdout.split() == list(PROGRAMS)


def test_firmware_protocol_version_names_what_the_firmware_must_match():
    from firmware_protocol.codec import PROTOCOL_VERSION, SCHEMA_CRC32
    r = subprocess.run([sys.executable, "-m", "firmware_protocol", "--version"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0
    assert r.stdout == (f"firmware_protocol: protocol {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}"
                        f", schema CRC-32 0x{SCHEMA_CRC32:08X}\n")
