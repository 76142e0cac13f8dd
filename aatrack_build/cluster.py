"""Build stages and tracker runs as Ray tasks (``aatrack build|sweep|track ... --ray ADDRESS``).

Each (sequence, stage) is one task that waits on its upstream stages' tasks and asks for the CPUs the stage
uses (``cpus_of``). A task runs the stage through the same command as a local build: the fingerprint
decides whether it runs, outputs are published atomically, the stamp is written last. A task whose worker dies
(a node lost, a process killed) is retried, and the stage resumes from its work folder. A stage that fails with
an error of the project's (bad input, a stage that cannot give a trustworthy result) is not retried, and its
one-line error reaches the terminal as it does locally.

The one requirement of a real cluster: every node sees the project checkout, its environment and the build
folder at the same paths (a shared file system). A stage reads its inputs and writes its outputs in the build
folder; passing them through Ray's object store instead would move every frame and depth map through the head
node and need a final copy, and would break resuming a killed stage from its work folder.

Ray is imported here only, and only with ``--ray``.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

from aatrack_core import manifest as mf
from aatrack_core.errors import AatrackError
from aatrack_core.ui import console, info


def cpus_of(p, name: str) -> int:
    """CPUs a stage asks for: the threads its config gives it (SfM extracts and matches on ``threads``, two by
    default, and maps on one; the depth stage matches its stereo pairs on ``threads``), one for a stage without such
    a setting (``build`` caps it at the largest node)."""
    return max(int(getattr(p.config(name), "threads", 1)), 1)


RETRIES = 2
"""Times a task is run again after its worker died (not after an error of the stage's own)."""
LOCAL = ("", "local")
"""``--ray`` values that start a Ray instance on this machine; anything else is a cluster address ('auto' reads
RAY_ADDRESS or the cluster started on this machine)."""


def connect(address: str):
    """Ray, connected to ``address`` (or a new local instance)."""
    import ray

    if not ray.is_initialized():
        env = {"env_vars": {"AATRACK_NO_PROGRESS": "1"}}
        if address in LOCAL:
            ray.init(runtime_env=env, include_dashboard=False, log_to_driver=True)
        else:
            ray.init(address=address, runtime_env=env, log_to_driver=True)
    return ray


def _largest_node_cpus(ray) -> float:
    return max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")), default=1.0)


def attempts_log(layout, stage: str) -> Path:
    """One line per attempt of a stage on the cluster: the worker's process id, the node's address, the time."""
    return layout.dir / ".work" / "ray" / f"{stage}.log"


def die_with_parent() -> None:
    """In a child process: be killed when the process that started it dies (Linux; elsewhere nothing). A stage's
    process on a cluster worker calls it, so that a retry never overlaps an orphan still writing."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _run_stage(manifest_path: str, root: str, name: str, forced: bool, *upstream) -> str:
    """One stage of one sequence on a worker: the very command a local build of that stage runs
    (``aatrack build SEQ --until STAGE``, its upstream already fresh), in its own process that dies with the worker:
    the stage loads what a local build loads, and a retry never overlaps an orphan still writing. Its attempt is
    logged in ``attempts_log``; a stage that fails with the project's error raises it (not retried)."""
    import subprocess
    import sys

    import ray

    from .pipeline import Pipeline

    p = Pipeline(mf.load(manifest_path), Path(root))
    log = attempts_log(p.layout, name)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"{os.getpid()} {ray.util.get_node_ip_address()} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
    cmd = [sys.executable, "-m", "aatrack_build.cli", "build", manifest_path, "--root", root, "--until", name]
    if forced:
        cmd += ["--force", name]
    r = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=die_with_parent,
                       env={**os.environ, "AATRACK_NO_PROGRESS": "1"})
    sys.stderr.write(r.stderr)
    if r.returncode == 0:
        return "done"
    errors = [ln[len("Error: "):] for ln in r.stderr.splitlines() if ln.startswith("Error: ")]
    if errors:
        raise AatrackError(errors[0])
    raise RuntimeError(f"{p.manifest.name}:{name}: the stage's process ended with {r.returncode}: "
                       f"{r.stderr.strip().splitlines()[-1:]}")


def _cause(e: Exception) -> Exception:
    """The stage's own error inside Ray's task error (upstream failures arrive wrapped the same way)."""
    import ray

    while isinstance(e, ray.exceptions.RayTaskError) and isinstance(getattr(e, "cause", None), Exception):
        e = e.cause
    return e


def build(ms: list[mf.Manifest], until, force, root: Path, address: str, keep_going: bool = True) -> list[str]:
    """Every stage of every sequence as Ray tasks (the stage graph as task dependencies); returns the sequences
    that failed, each one's error printed as a local build prints it."""
    from .pipeline import Pipeline

    root = Path(root).resolve()
    plans = []
    for m in ms:  # names, templates and configs are checked here, before anything is scheduled
        p = Pipeline(m, root)
        plans.append((m, p, *p.plan(until, force)))
    ray = connect(address)
    task = ray.remote(_run_stage)
    top = _largest_node_cpus(ray)
    last = {}
    for m, p, plan, forced in plans:
        refs = {}
        for name in plan:
            refs[name] = task.options(num_cpus=min(cpus_of(p, name), top), max_retries=RETRIES,
                                      retry_exceptions=False, name=f"{m.name}:{name}").remote(
                str(Path(m.path).resolve()), str(root), name, name in forced,
                *[refs[d] for d in p.deps(name) if d in refs])
        last[m.name] = refs[plan[-1]]
        info(f"  {m.name}: {len(plan)} stages scheduled on the cluster")
    failed = []
    for name, ref in last.items():
        try:
            ray.get(ref)
            info(f"[green]✓[/] {name} built on the cluster")
        except ray.exceptions.RayError as e:
            err = _cause(e)
            if not isinstance(err, AatrackError):
                raise
            if not keep_going:
                raise err from None
            console.print(f"[red]Error:[/] {err}", soft_wrap=True)
            failed.append(name)
    return failed


def map_jobs(fn, jobs: list, address: str, cpus: float = 1.0):
    """``fn`` over ``jobs`` as Ray tasks (``cpus`` each), yielding results as they finish."""
    ray = connect(address)
    task = ray.remote(fn).options(num_cpus=cpus, max_retries=RETRIES, retry_exceptions=False)
    pending = [task.remote(j) for j in jobs]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        try:
            yield ray.get(done[0])
        except ray.exceptions.RayError as e:
            raise _cause(e) from None


def _free_ports(n: int) -> list[int]:
    import socket

    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def start_local_cluster(workers: int = 2, cpus: int = 1, temp_dir: str | None = None,
                        head_cpus: int | None = None) -> str:
    """A head and ``workers`` worker nodes on this machine, each a separate ``ray start`` with ``cpus`` CPUs (the
    head ``head_cpus``, default the same; the tests' and the bench's cluster); returns its address.
    ``stop_local_cluster`` ends it."""
    import shutil
    import subprocess
    import sys
    import tempfile

    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or "ray"
    temp_dir = temp_dir or tempfile.mkdtemp(prefix="rt", dir="/tmp")  # short: Ray's sockets live under it
    # token authentication on every node and in this process (the driver), with the user's token (made if none)
    os.environ["RAY_AUTH_MODE"] = "token"
    subprocess.run([ray_cli, "get-auth-token", "--generate"], capture_output=True, timeout=60)
    common = ["--disable-usage-stats", f"--temp-dir={temp_dir}", "--object-store-memory=100000000"]
    address = None
    for k in range(workers + 1):
        p = _free_ports(7)
        node = [f"--node-manager-port={p[0]}", f"--object-manager-port={p[1]}", f"--metrics-export-port={p[2]}",
                f"--dashboard-agent-listen-port={p[3]}", f"--dashboard-agent-grpc-port={p[4]}",
                f"--runtime-env-agent-port={p[5]}"]
        first = ["--head", f"--port={p[6]}", "--include-dashboard=false"] if k == 0 else [f"--address={address}"]
        n_cpus = cpus if k or head_cpus is None else head_cpus
        first.append(f"--num-cpus={n_cpus}")
        r = subprocess.run([ray_cli, "start", *first, *common, *node], capture_output=True, text=True, timeout=180)
        if r.returncode:
            stop_local_cluster()
            raise AatrackError(f"ray start failed: {(r.stderr or r.stdout).strip().splitlines()[-1]}")
        if k == 0:  # the head binds the machine's own address; the workers join it there
            found = re.search(r"ray start --address='([^']+)'", r.stdout + r.stderr)
            address = found.group(1) if found else f"127.0.0.1:{p[6]}"
    return address


def stop_local_cluster() -> None:
    """``ray stop --force``: ends every Ray process of this user on this machine."""
    import shutil
    import subprocess
    import sys

    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or "ray"
    subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)
