"""The command line as a user types it."""

import os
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


def test_checks_in_parallel_print_each_report_whole_and_fail_on_a_miss(tiny_build):
    """`aatrack check A B --jobs 2` (as `make dataset` runs it): each sequence's report comes whole, and one that
    cannot be checked fails the command after the others are reported."""
    root = str(tiny_build.layout.dir.parent)
    env = {k: v for k, v in os.environ.items() if k != "AATRACK_QUIET"}  # the report is what is checked
    r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "check", "tiny", "seq1", "--jobs", "2",
                        "--root", root], capture_output=True, text=True, env=env)
    assert r.returncode == 1, r.stdout + r.stderr
    report = r.stdout[r.stdout.index("tiny: PASSED"):]
    assert "wrote" in report and report.index("wrote") > report.rindex("  ok   "), r.stdout  # not interleaved
    assert "nothing is built for seq1" in r.stdout + r.stderr and "checks failed for seq1" in r.stderr
