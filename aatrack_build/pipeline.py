"""The stage graph and its runner.

A stage runs only when its fingerprint (checksums of its inputs, its effective
config, its code version) differs from the stamp of its last finished run.
A stage writes its outputs under temporary names and renames them when they
are complete; the runner deletes the old stamp before a stage starts and writes
the new one last, so a stage killed at any point leaves nothing that passes for
finished.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from aatrack_core import manifest as mf
from aatrack_core.errors import ConfigError, StageError
from aatrack_core.fsutil import HashCache, atomic_write_text, remove
from aatrack_core.layout import Layout
from aatrack_core.ui import info

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BUILD_ROOT = ROOT / "build"


def _cpu_seconds() -> float:
    """CPU seconds this process and its finished children used so far (a stage's worker processes included:
    a pool's processes count once they are joined). Beside the wall time in a stamp: with two sequences built side
    by side, a stage's wall time depends on what the other build does meanwhile, its CPU time does not."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def code_version(mod) -> str:
    """Digest of a stage module's source and of the modules it names in ``CODE``: a stage whose code changed is
    stale, and a stage's resumable scratch made by other code is not reused."""
    files = [Path(mod.__file__)]
    for extra in getattr(mod, "CODE", ()):
        spec = importlib.util.find_spec(extra)
        if spec and spec.origin:
            files.append(Path(spec.origin))
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class StageDef:
    name: str
    deps: tuple[str, ...]
    module: str
    help: str


GRAPH: tuple[StageDef, ...] = (
    StageDef("synth", (), "aatrack_build.synth", "render the generated AU-AIR-format input and its truth (synth sequences only)"),
    StageDef("ingest", ("synth",), "aatrack_build.ingest", "AU-AIR annotations + frames -> frames.parquet, detections.parquet"),
    StageDef("sfm", ("ingest",), "aatrack_build.sfm", "pycolmap SfM -> sfm/ model, poses.parquet"),
    StageDef("cloud", ("sfm",), "aatrack_build.cloud", "filter the cloud, RANSAC ground plane, metric ground frame"),
    StageDef("depth", ("cloud",), "aatrack_build.depth", "bake a depth map for every registered frame"),
    StageDef("tracks", ("depth",), "aatrack_build.tracks", "link detections into tracks with occlusion flags"),
    # check reads every artifact (and truth/), so all of them are its inputs
    StageDef("check", ("synth", "ingest", "sfm", "cloud", "depth", "tracks"), "aatrack_build.check",
             "data-quality checks -> quality.json"),
)
STAGES = {s.name: s for s in GRAPH}


def implemented(stage: StageDef) -> bool:
    return importlib.util.find_spec(stage.module) is not None


@dataclass
class State:
    stage: str
    status: str  # fresh | stale | missing | unavailable | skipped
    reason: str


class Pipeline:
    """The stages of one sequence, its layout and its manifest."""

    def __init__(self, manifest: mf.Manifest, root: Path | None = None):
        self.manifest = manifest
        self.layout = Layout(Path(root) if root else DEFAULT_BUILD_ROOT, manifest.name)
        self.cache = HashCache(self.layout.hash_cache)
        self._modules: dict[str, object] = {}
        self._fresh_cache: dict[str, bool] = {}

    # ------------------------------------------------------------------ graph
    def stages(self) -> list[StageDef]:
        """Stages that apply to this sequence, in order."""
        out = []
        for s in GRAPH:
            if s.name == "synth" and self.manifest.source.kind != "synth":
                continue
            out.append(s)
        return out

    def deps(self, name: str) -> list[str]:
        names = {s.name for s in self.stages()}
        return [d for d in STAGES[name].deps if d in names]

    def upstream(self, name: str) -> list[str]:
        """The stage and everything it depends on, in run order."""
        need: set[str] = set()
        todo = [name]
        while todo:
            n = todo.pop()
            if n not in need:
                need.add(n)
                todo.extend(self.deps(n))
        return [s.name for s in self.stages() if s.name in need]

    def downstream(self, name: str) -> list[str]:
        out = {name}
        for s in self.stages():
            if any(d in out for d in self.deps(s.name)):
                out.add(s.name)
        return [s.name for s in self.stages() if s.name in out]

    def module(self, name: str):
        if name not in self._modules:
            self._modules[name] = importlib.import_module(STAGES[name].module)
        return self._modules[name]

    def config(self, name: str):
        mod = self.module(name)
        where = f"{self.manifest.path}: [stages.{name}]"
        overrides = dict(self.manifest.stages.get(name, {}))
        if name == "synth":
            overrides = {**self.manifest.synth, **overrides}
            where = f"{self.manifest.path}: [synth]"
        return mf.build_config(mod.Config, overrides, where)

    # ------------------------------------------------------------ fingerprint
    def _rel(self, p: Path) -> str:
        try:
            return p.resolve().relative_to(self.layout.dir.resolve()).as_posix()
        except ValueError:
            return str(p.resolve())

    def inputs(self, name: str) -> list[Path]:
        mod = self.module(name)
        own = list(mod.inputs(self.layout, self.manifest, self.config(name))) if hasattr(mod, "inputs") else []
        for d in self.deps(name):
            # truth/ is for checks and benchmarks only: no building stage reads it, so it is only check's input
            own.extend(p for p in self.module(d).outputs(self.layout) if p != self.layout.truth or name == "check")
        return own

    def code_version(self, name: str) -> str:
        return code_version(self.module(name))

    def fingerprint(self, name: str) -> dict:
        inputs = {}
        for p in self.inputs(name):
            inputs[self._rel(p)] = self.cache.digest(p) if p.exists() else "missing"
        cfg = mf.config_dict(self.config(name))
        parts = {"code": self.code_version(name), "config": cfg, "inputs": inputs}
        parts["fingerprint"] = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()
        return parts

    def read_stamp(self, name: str) -> dict | None:
        p = self.layout.stamp(name)
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except ValueError:
            return None

    # ----------------------------------------------------------------- status
    def state(self, name: str, verify: bool = False) -> State:
        st = STAGES[name]
        if not implemented(st):
            return State(name, "unavailable", "not implemented in this version")
        stamp = self.read_stamp(name)
        if stamp is None:
            return State(name, "missing", "never finished")
        for d in self.deps(name):
            if d in self._fresh_cache and not self._fresh_cache[d]:
                return State(name, "stale", f"upstream '{d}' is not fresh")
        fp = self.fingerprint(name)
        if fp["fingerprint"] != stamp.get("fingerprint"):
            reasons = []
            if fp["code"] != stamp.get("code"):
                reasons.append("code changed")
            old_cfg = stamp.get("config", {})
            changed = sorted(k for k in set(fp["config"]) | set(old_cfg) if fp["config"].get(k) != old_cfg.get(k))
            if changed:
                reasons.append("config changed: " + ", ".join(changed))
            old_in = stamp.get("inputs", {})
            diff = sorted(k for k in set(fp["inputs"]) | set(old_in) if fp["inputs"].get(k) != old_in.get(k))
            if diff:
                more = f" (+{len(diff) - 3} more)" if len(diff) > 3 else ""
                reasons.append("input changed: " + ", ".join(diff[:3]) + more)
            return State(name, "stale", "; ".join(reasons) or "fingerprint changed")
        for rel, digest in stamp.get("outputs", {}).items():
            p = self.layout.dir / rel
            if not p.exists():
                return State(name, "stale", f"output {rel} is missing")
            if self.cache.digest(p, verify=verify) != digest:
                return State(name, "stale", f"output {rel} does not match its checksum")
        return State(name, "fresh", f"built {stamp.get('finished_at', '?')}")

    def status(self, verify: bool = False) -> list[State]:
        self._fresh_cache = {}
        out = []
        for s in self.stages():
            stt = self.state(s.name, verify)
            self._fresh_cache[s.name] = stt.status == "fresh"
            out.append(stt)
        self.cache.save()
        return out

    # -------------------------------------------------------------------- run
    def run(self, until: str | None = None, force: str | None = None) -> list[State]:
        """Run every stage up to ``until`` that is not fresh; ``force`` reruns one stage and all downstream."""
        plan, forced = self.plan(until, force)
        self._fresh_cache = {}
        results = [self.step(name, name in forced) for name in plan]
        self.cache.save()
        return results

    def plan(self, until: str | None = None, force: str | None = None) -> tuple[list[str], set[str]]:
        """The stages a build up to ``until`` visits, in run order, and those ``force`` reruns; checks the names,
        the template flag and every stage's config first (a typo stops the build before hours of work)."""
        names = [s.name for s in self.stages()]
        if until is not None and until not in names:
            raise ConfigError(f"unknown stage '{until}' for {self.manifest.name} (stages: {', '.join(names)})")
        if force is not None and force not in names:
            raise ConfigError(f"unknown stage '{force}' for {self.manifest.name} (stages: {', '.join(names)})")
        if self.manifest.template:
            raise ConfigError(f"{self.manifest.path} is a template: fill in the paths of your AU-AIR copy and set template = false")
        if until is None:
            avail = [n for n in names if implemented(STAGES[n])]
            until = avail[-1]
        for name in names:
            if implemented(STAGES[name]):
                self.config(name)
        plan = self.upstream(until)
        for name in plan:
            if not implemented(STAGES[name]):
                raise StageError(f"stage '{name}' is not implemented in this version; build up to an earlier stage")
        return plan, set(self.downstream(force)) if force else set()

    def step(self, name: str, forced: bool = False) -> State:
        """Run one stage unless it is fresh (its upstream must be built): 'skipped' or 'built'."""
        stt = State(name, "stale", "forced") if forced else self.state(name)
        if stt.status == "fresh":
            info(f"[green]✓[/] {self.manifest.name}:{name} fresh, skipped")
            self._fresh_cache[name] = True
            return State(name, "skipped", stt.reason)
        info(f"[bold]▶[/] {self.manifest.name}:{name} ({stt.status}: {stt.reason})")
        self._run_stage(name)
        self._fresh_cache[name] = True
        return State(name, "built", "ok")

    def run_only(self, name: str) -> None:
        """Run one stage on the artifacts as they are, building nothing upstream (``aatrack check``)."""
        if not self.layout.dir.is_dir() or not any(self.read_stamp(d) for d in self.upstream(name) if d != name):
            raise ConfigError(f"nothing is built for {self.manifest.name} under {self.layout.root}: "
                              f"run `aatrack build {self.manifest.name}` first")
        self.config(name)
        self._run_stage(name)
        self.cache.save()

    def _run_stage(self, name: str) -> None:
        mod = self.module(name)
        cfg = self.config(name)
        remove(self.layout.stamp(name))  # nothing passes for finished while the stage runs
        self.layout.dir.mkdir(parents=True, exist_ok=True)
        fp = self.fingerprint(name)
        t0, c0 = time.time(), _cpu_seconds()
        mod.run(cfg, self.layout, self.manifest)
        outs = {}
        for p in mod.outputs(self.layout):
            if not p.exists():
                raise StageError(f"stage '{name}' finished without writing {self._rel(p)}")
            outs[self._rel(p)] = self.cache.digest(p, verify=True)
        stamp = {
            "stage": name,
            **fp,
            "outputs": outs,
            "seconds": round(time.time() - t0, 3),
            "cpu_seconds": round(_cpu_seconds() - c0, 3),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        atomic_write_text(self.layout.stamp(name), json.dumps(stamp, indent=1, default=str))
        self._write_effective_config()
        self.cache.save()
        info(f"[green]✓[/] {self.manifest.name}:{name} done in {stamp['seconds']:.1f} s "
             f"(CPU {stamp['cpu_seconds']:.1f} s)")

    def _write_effective_config(self) -> None:
        cfgs = {}
        for s in self.stages():
            if implemented(s):
                cfgs[s.name] = mf.config_dict(self.config(s.name))
        atomic_write_text(self.layout.effective_config, json.dumps({"sequence": self.manifest.name, "stages": cfgs}, indent=2, default=str))
