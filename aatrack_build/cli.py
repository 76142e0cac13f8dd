"""The ``aatrack`` command line: a thin layer over the library."""

from __future__ import annotations

import os
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Optional

import typer

from aatrack_core import manifest as mf
from aatrack_core.errors import AatrackError, ConfigError, StageError
from aatrack_core.threads import shared_cores_env
from aatrack_core.ui import console, out

app = typer.Typer(
    name="aatrack",
    help="Build AU-AIR-Track style datasets (tracks, SfM, ground plane, depth maps) and track objects in them.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

RootOpt = Annotated[Optional[Path], typer.Option("--root", help="Build folder (default: ./build, or $AATRACK_BUILD).")]
RayOpt = Annotated[Optional[str], typer.Option(
    "--ray", help="Run on a Ray cluster: its address (host:port, or 'auto' for RAY_ADDRESS / the cluster on this "
                  "machine); 'local' or '' starts Ray on this machine. Needs `make ray`.")]
SeqArg = Annotated[list[str], typer.Argument(help="Sequence names from data_manifests/ (or manifest paths); 'all' for every non-template manifest.")]


def _root(root: Optional[Path]) -> Optional[Path]:
    if root is not None:
        return root
    env = os.environ.get("AATRACK_BUILD")
    return Path(env) if env else None


def _manifests(seqs: list[str]) -> list[mf.Manifest]:
    if seqs == ["all"]:
        return mf.all_manifests()
    return [mf.load(s) for s in seqs]


def _pipeline(m: mf.Manifest, root):
    from .pipeline import Pipeline

    return Pipeline(m, _root(root))


@app.command(epilog="Example: aatrack build seq0 seq1   |   aatrack build tiny --until ingest --force ingest   |   "
                     "aatrack build seq0 seq1 --ray 127.0.0.1:6379")
def build(
    seqs: SeqArg,
    until: Annotated[Optional[str], typer.Option(help="Last stage to run (default: every available stage).")] = None,
    force: Annotated[Optional[str], typer.Option(help="Rerun this stage and everything downstream of it.")] = None,
    jobs: Annotated[int, typer.Option(help="Build this many sequences at once, each in its own process (mapping is mostly single-threaded, so 2 fill 2 cores).")] = 1,
    ray: RayOpt = None,
    root: RootOpt = None,
):
    """Run every stage that is missing or stale (skips fresh ones)."""
    ms = _manifests(seqs)
    failed = build_many(ms, until, force, jobs, root, keep_going=len(ms) > 1, ray=ray)
    if failed:
        raise StageError(f"build failed for {', '.join(failed)}; its error is printed above")


def build_many(ms: list[mf.Manifest], until, force, jobs: int, root, keep_going: bool = True,
               log_dir: Optional[Path] = None, ray: Optional[str] = None) -> list[str]:
    """Build every sequence (``jobs`` at a time, each in its own process when more than one; or every stage a
    task on the Ray cluster at ``ray``); returns the ones that failed. ``log_dir``: each sequence's log goes to
    ``log_dir/<name>.log`` instead of the terminal (not with Ray: the workers' lines come to the terminal)."""
    if ray is not None:
        from . import cluster
        from .pipeline import DEFAULT_BUILD_ROOT

        return cluster.build(ms, until, force, _root(root) or DEFAULT_BUILD_ROOT, ray, keep_going)
    if jobs > 1 and len(ms) > 1 or log_dir is not None:
        return _build_parallel(ms, until, force, jobs, root, log_dir)
    failed = []
    for m in ms:  # every sequence is built; the failures are listed at the end (as with --jobs)
        try:
            _pipeline(m, root).run(until=until, force=force)
        except AatrackError as e:
            if not keep_going:
                raise
            console.print(f"[red]Error:[/] {e}", soft_wrap=True)
            failed.append(m.name)
    return failed


def _build_parallel(ms: list[mf.Manifest], until, force, jobs: int, root, log_dir: Optional[Path] = None) -> list[str]:
    """One `aatrack build` process per sequence, at most ``jobs`` at a time; progress bars off, log lines kept."""
    cmds = {}
    for m in ms:
        cmd = [sys.executable, "-m", "aatrack_build.cli", "build", str(m.path)]
        for opt, val in (("--until", until), ("--force", force), ("--root", _root(root))):
            if val is not None:
                cmd += [opt, str(val)]
        cmds[m.name] = cmd
    return _in_processes(cmds, jobs, log_dir, done=None if log_dir is None else "built")


def _in_processes(cmds: dict[str, list[str]], jobs: int, log_dir: Optional[Path] = None, echo: bool = False,
                  done: Optional[str] = None) -> list[str]:
    """Each command (name -> argv) in its own process, at most ``jobs`` at a time, with progress bars off and
    NumPy's BLAS threads shared out (``shared_cores_env``); returns the names that exited non-zero, in order.
    Output goes to the terminal as it comes, or with ``log_dir`` to ``log_dir/<name>.log``: ``echo`` prints a
    log whole when its process ends (one sequence's report not interleaved with another's), ``done`` is the word
    of the line a success prints."""
    import subprocess
    import time

    env = {**os.environ, "AATRACK_NO_PROGRESS": "1", **shared_cores_env(jobs, os.environ)}
    todo, running, failed = list(cmds), {}, []
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
    while todo or running:
        while todo and len(running) < jobs:
            name = todo.pop(0)
            log = open(log_dir / f"{name}.log", "w") if log_dir is not None else None
            running[name] = (subprocess.Popen(cmds[name], env=env, stdout=log,
                                              stderr=subprocess.STDOUT if log else None), log)
        for name, (proc, log) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[name]
            if log is not None:
                log.close()
                if echo:
                    sys.stdout.write((log_dir / f"{name}.log").read_text())
                    sys.stdout.flush()
            if proc.returncode != 0:
                failed.append(name)
                console.print(f"[red]✗[/] {name} failed (exit {proc.returncode})")
            elif done is not None:
                console.print(f"[green]✓[/] {name} {done}")
        time.sleep(0.2)
    return [n for n in cmds if n in failed]


@app.command(epilog="Example: aatrack sweep 8   |   aatrack sweep 2 --frames 150 --first-seed 5010")
def sweep(
    n: Annotated[int, typer.Argument(help="Number of random variants.")] = 8,
    first_seed: Annotated[int, typer.Option(help="Seed of the first variant (seq0/seq1/tiny's seeds are skipped).")] = 5000,
    frames: Annotated[int, typer.Option(help="Frames per variant (5 fps).")] = 200,
    width: Annotated[int, typer.Option(help="Frame width in pixels.")] = 640,
    height: Annotated[int, typer.Option(help="Frame height in pixels.")] = 360,
    jobs: Annotated[int, typer.Option(help="Variants built at once, each in its own process.")] = 2,
    relief: Annotated[float, typer.Option(help="The ground rises and falls by this many metres (0: flat).")] = 0.0,
    ray: RayOpt = None,
    root: RootOpt = None,
):
    """Build N randomized generated variants (scene family, flight, altitude, pitch, field of view, densities),
    check each against its truth and write sweep/report.{md,json,png} with every figure, the median and the worst.
    A failing variant does not stop the others."""
    from . import sweep as sw
    from .pipeline import DEFAULT_BUILD_ROOT

    r = _root(root) or DEFAULT_BUILD_ROOT
    for p in sw.run(n, first_seed, frames, width, height, jobs, r, ray=ray, relief_m=relief):
        out.print(f"wrote {p}")


@app.command("build-depth", epilog="Example: aatrack build-depth seq1")
def build_depth(seqs: SeqArg, force: Annotated[Optional[str], typer.Option(help="Rerun this stage and downstream.")] = None,
                root: RootOpt = None):
    """Bake depth maps, running whatever upstream stage is missing or stale."""
    for m in _manifests(seqs):
        _pipeline(m, root).run(until="depth", force=force)


@app.command(epilog="Example: aatrack status seq0   |   aatrack status tiny --verify")
def status(seqs: SeqArg, verify: Annotated[bool, typer.Option(help="Re-read every output to check its checksum.")] = False,
           root: RootOpt = None):
    """Show each stage as fresh, stale, missing or unavailable, and why."""
    from rich.table import Table

    colours = {"fresh": "green", "stale": "yellow", "missing": "red", "unavailable": "dim"}
    for m in _manifests(seqs):
        p = _pipeline(m, root)
        t = Table(title=f"{m.name}  ({p.layout.dir})", title_justify="left")
        t.add_column("stage")
        t.add_column("status")
        t.add_column("why")
        for s in p.status(verify=verify):
            c = colours.get(s.status, "white")
            t.add_row(s.stage, f"[{c}]{s.status}[/]", s.reason)
        out.print(t)


@app.command(epilog="Example: aatrack check tiny   |   aatrack check seq0 --build   (exit 1 when a check fails)")
def check(seqs: SeqArg,
          build: Annotated[bool, typer.Option(help="Build whatever is missing or stale first (default: check the artifacts as they are).")] = False,
          jobs: Annotated[int, typer.Option(help="Check this many sequences at once, each in its own process (each report printed whole as it ends).")] = 1,
          root: RootOpt = None):
    """Data-quality checks of a built sequence: schemas, consistency, thresholds, errors against truth.

    Without --build nothing is rebuilt: a damaged artifact is reported, not silently replaced.
    """
    failed = []
    ms = _manifests(seqs)
    parallel = jobs > 1 and len(ms) > 1
    if parallel:
        import tempfile

        cmds = {m.name: [sys.executable, "-m", "aatrack_build.cli", "check", str(m.path)]
                + (["--build"] if build else []) + (["--root", str(_root(root))] if _root(root) else []) for m in ms}
        with tempfile.TemporaryDirectory() as d:
            failed = _in_processes(cmds, jobs, Path(d), echo=True)
    for m in [] if parallel else ms:
        p = _pipeline(m, root)
        try:
            if build:
                p.run(until="check")
            else:
                p.run_only("check")
        except StageError as e:
            if len(ms) == 1:
                raise
            console.print(f"[red]Error:[/] {e}", soft_wrap=True)
            failed.append(m.name)
        out.print(f"wrote {p.layout.quality} and {p.layout.dir / 'quality.txt'}")
    if failed:
        raise StageError(f"checks failed for {', '.join(failed)}")


@app.command(epilog="Example: aatrack track all   |   aatrack track sweep --runs 2   |   "
                     "aatrack track seq1 --object 3 --variant 3d --video out.mp4   |   "
                     "aatrack track data/uav123/boat1 --variant original")
def track(
    seqs: Annotated[list[str], typer.Argument(help="Built sequences (names or manifest paths); 'all' for every built "
                                                   "sequence of data_manifests/, 'sweep' for every built variant of "
                                                   "the last sweep; or folders of GOT-10k, LaSOT, OTB/UAV123 or VOT "
                                                   "single-object sequences (original and 2d variants).")],
    object_id: Annotated[Optional[int], typer.Option("--object", help="Track one object: its track_id, or its truth object id when scored against the truth.")] = None,
    variant: Annotated[Optional[str], typer.Option(help="original, 2d or 3d (default: all three).")] = None,
    appearance: Annotated[Optional[str], typer.Option(help="Appearance model (default: all).")] = None,
    runs: Annotated[int, typer.Option(help="Runs per tracker and object.")] = 5,
    video: Annotated[Optional[Path], typer.Option(help="With --object: write an overlay video (boxes, particles).")] = None,
    ground_truth: Annotated[str, typer.Option(help="Score against 'truth' (the generator's), 'tracks' (the built "
                                                  "tracks) or 'auto' (the truth where there is one and no hand-made "
                                                  "annotation was imported as the tracks).")] = "auto",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="A 3d filter parameter as FIELD=VALUE "
                                                                    "(repeatable), e.g. redetect_windows=0.")] = None,
    out_dir: Annotated[Optional[Path], typer.Option("--out", help="Results folder (default: <root>/results, "
                                                                     "<root>/sweep/results for 'sweep').")] = None,
    ray: RayOpt = None,
    root: RootOpt = None,
):
    """Run tracker variants on built sequences and write the results table (Markdown, CSV, JSON, plots): one row
    per sequence and, with several, the pooled objects."""
    from aatrack_track.appearance import APPEARANCE
    from aatrack_track.filters import VARIANTS
    from aatrack_track.run import RunConfig, run_all

    from .pipeline import DEFAULT_BUILD_ROOT

    from aatrack_track.sot import layout_of

    r = _root(root) or DEFAULT_BUILD_ROOT
    sot = any(layout_of(Path(s)) for s in seqs)  # public single-object sequences: no 3D context
    variants = (variant,) if variant else tuple(v for v in VARIANTS if not (sot and v == "3d"))
    apps = (appearance,) if appearance else tuple(APPEARANCE)
    for v in variants:
        if v not in VARIANTS:
            raise ConfigError(f"unknown variant '{v}' (choose from {', '.join(VARIANTS)})")
    for a in apps:
        if a not in APPEARANCE:
            raise ConfigError(f"unknown appearance model '{a}' (choose from {', '.join(APPEARANCE)})")
    params = []
    for kv in set_ or []:
        k, sep, v = kv.partition("=")
        if not sep:
            raise ConfigError(f"--set {kv}: expected FIELD=VALUE")
        try:
            params.append((k.strip(), tomllib.loads(f"v = {v.strip()}")["v"]))
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"--set {kv}: the value must be a number, true/false or a quoted string") from None
    if seqs == ["all"]:
        names = [m.name for m in mf.all_manifests() if (r / m.name / "tracks.parquet").exists()]
    elif seqs == ["sweep"]:
        names = [str(p) for p in sorted((r / "sweep" / "manifests").glob("*.toml"))
                 if (r / p.stem / "tracks.parquet").exists()]
        out_dir = out_dir or r / "sweep" / "results"
    else:
        names = seqs
    if not names:
        what = "sweep variant" if seqs == ["sweep"] else "sequence"
        raise ConfigError(f"no built {what} under {r}: run `aatrack {'sweep 8' if seqs == ['sweep'] else 'build seq0 seq1'}` first")
    if object_id is not None:
        from aatrack_track.run import _sequence, track_object
        from aatrack_track.evaluate import f_max
        from aatrack_track.video import write_video

        if len(names) != 1:
            raise ConfigError("--object needs exactly one sequence")
        seq = _sequence(names[0], str(r), ground_truth)
        if object_id not in seq.objects():
            what = "truth object" if seq.ground_truth == "truth" else "track_id"
            raise ConfigError(f"{seq.manifest.name}: no {what} {object_id} (have {', '.join(map(str, seq.objects()))})")
        for v in variants:
            res = track_object(seq, object_id, v, apps[0], 0, keep_debug=video is not None, params=params)
            out.print(f"{seq.manifest.name} object {object_id} {v} {apps[0]}: f_max = {f_max(res['gt'], res['present'], res['pred'], res['conf']):.3f}")
            if video is not None:
                path = video if len(variants) == 1 else video.with_name(f"{video.stem}_{v}{video.suffix}")
                write_video(seq, res, path)
                out.print(f"wrote {path}")
        return
    out_dir = out_dir or r / "results"
    run_all(names, r, RunConfig(runs=runs, variants=variants, appearance=apps, ground_truth=ground_truth,
                                params=tuple(params)), out_dir=out_dir, ray=ray)
    out.print((out_dir / "results.md").read_text())
    out.print(f"wrote {out_dir}/results.md, results.csv, results.json, f_curves.png, f_final.png")


@app.command(epilog="Example: aatrack viz seq0   |   aatrack viz tiny --no-video")
def viz(seqs: SeqArg,
        video: Annotated[bool, typer.Option(help="Also run the 3d tracker on one object and write its overlay video.")] = True,
        object_id: Annotated[Optional[int], typer.Option("--object", help="Track for the video (default: the longest occluded one).")] = None,
        root: RootOpt = None):
    """Pictures of a built sequence: AU-AIR boxes, tracks with occlusion flags, depth maps, the 3D scene (PNG + PLY),
    tracks on the ground plane, a tracker overlay video and the results plots."""
    from . import viz as v
    from .pipeline import DEFAULT_BUILD_ROOT

    r = _root(root) or DEFAULT_BUILD_ROOT
    for m in _manifests(seqs):
        for p in v.write_all(r, m, video=video, track_id=object_id):
            out.print(f"wrote {p}")


@app.command(epilog="Example: aatrack export seq0 --format got10k   |   aatrack export seq0 seq1 --format mot --out exports/mot")
def export(seqs: SeqArg,
           fmt: Annotated[str, typer.Option("--format", help="got10k, lasot, mot or vot.")],
           out_dir: Annotated[Optional[Path], typer.Option("--out", help="Export folder (default: <build>/export/<format>).")] = None,
           copy: Annotated[bool, typer.Option(help="Copy the frames instead of hard-linking them.")] = False,
           root: RootOpt = None):
    """Write built sequences in a tracker toolkit's layout (one folder per tracked object for GOT-10k, LaSOT and
    VOT; MOTChallenge's gt.txt with visibility), with camera poses, intrinsics, ground plane and depth maps beside
    them (docs/export.md)."""
    from . import export as ex
    from .pipeline import DEFAULT_BUILD_ROOT
    from aatrack_core.layout import Layout

    if fmt not in ex.FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(ex.FORMATS)}, not {fmt!r}")
    r = _root(root) or DEFAULT_BUILD_ROOT
    dest = out_dir or r / "export" / fmt
    for m in _manifests(seqs):
        for p in ex.export(m, Layout(r, m.name), fmt, dest, copy=copy):
            out.print(f"wrote {p}")


@app.command("manifests", epilog="Example: aatrack manifests")
def list_manifests():
    """List the sequence manifests in data_manifests/."""
    for m in mf.all_manifests(include_templates=True):
        tag = " (template: fill in your AU-AIR paths)" if m.template else ""
        out.print(f"{m.name:14s} {m.source.kind:6s} {m.description}{tag}")


def main() -> None:
    debug = "--debug" in sys.argv
    if debug:
        sys.argv.remove("--debug")
    try:
        app(standalone_mode=False)
    except AatrackError as e:
        if debug:
            raise
        console.print(f"[red]Error:[/] {e}", soft_wrap=True)
        sys.exit(1)
    except (typer.Abort, KeyboardInterrupt):
        console.print("Aborted.")
        sys.exit(130)
    except Exception as e:  # usage errors: typer's own copy of click raises its own classes, so match by name
        kinds = {c.__name__ for c in type(e).__mro__}
        if "ClickException" in kinds:
            e.show()
            sys.exit(e.exit_code)
        if "Exit" in kinds:
            sys.exit(e.exit_code)
        raise


if __name__ == "__main__":
    main()
