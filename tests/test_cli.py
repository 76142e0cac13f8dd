"""The command line as a user types it."""

import subprocess
import sys

from typer.testing import CliRunner

from aatrack_build.cli import app


def test_help_lists_every_command_with_an_example():
    r = CliRunner().invoke(app, ["--help"])
    assert r.exit_code == 0
    names = [c.name for c in app.registered_commands]
    cmds = [n or c.callback.__name__ for n, c in zip(names, app.registered_commands)]
    for c in cmds:
        assert c.replace("_", "-") in r.output or c in r.output
        h = CliRunner().invoke(app, [c.replace("_", "-") if c != "list_manifests" else "manifests", "--help"])
        assert h.exit_code == 0 and "Example: aatrack" in h.output, c


def test_status_and_errors_from_the_shell(tmp_path):
    r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "status", "tiny", "--root", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "missing" in r.stdout and "synth" in r.stdout
    r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "build", "nope", "--root", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.startswith("Error: no manifest named 'nope'")
    r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "build", "auair_track_seq0", "--root", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "is a template" in r.stderr
    for argv, what in ((["track", "tiny", "--nope"], "No such option: --nope"), (["nosuchcmd"], "No such command")):
        r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", *argv], capture_output=True, text=True)
        assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr, r.stderr
