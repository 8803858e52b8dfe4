"""Resumable, checksummed pipeline stages.

A stage writes everything into ``OUT/.partial-<name>`` and, only when it has finished, gets a
``manifest.json`` (sha256 of every file, its parameters, the manifests of the stages it read, wall time)
and is renamed atomically to ``OUT/<name>``. A rerun skips a stage whose folder exists, whose files still
match their checksums and whose parameters and inputs are unchanged; anything else (a leftover
``.partial-*`` of an interrupted run, a modified file, new parameters) is discarded and recomputed, so a
rerun never trusts half-written output.

:meth:`Pipeline.run_all` runs a list of :class:`Stage` specs as a dependency graph: stages whose inputs
are done start as soon as a slot is free, up to ``jobs`` at once. Stages that only wait on a subprocess
(``lerobot-train``) may overlap. Stages that compute (``local=True``: datasets, evaluations, diagnostics)
either run in this process, never two at once, or, with ``workers=True`` and a :class:`Rebuild` recipe, each
in a worker process of its own (:mod:`lerobot_safety.reproduce.worker`), where they may overlap. Either way
global RNG state and torch threads are a stage's alone, so the same seed gives the same numbers whatever
``jobs`` is.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_safety.checkpoints import sha256_file
from lerobot_safety.reproduce.launcher import current as current_launcher
from lerobot_safety.reproduce.launcher import serving as launcher_serving
from lerobot_safety.reproduce.launcher import stage_env

MANIFEST = "manifest.json"


def folder_checksums(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): sha256_file(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != MANIFEST
    }


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class StageResult:
    name: str
    path: Path
    skipped: bool
    wall_s: float
    summary: str
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Rebuild:
    """How a worker process gets a stage back: ``target`` (``"package.module:function"``) called with the
    JSON-able ``kwargs`` returns ``(pipeline, stages)``, the same graph with the same stage parameters."""

    target: str
    kwargs: dict[str, Any]


@dataclass
class Stage:
    """One node of a pipeline graph (see :meth:`Pipeline.run_all`)."""

    name: str
    fn: Callable[[Path], tuple[str, dict[str, Any]]]
    params: dict[str, Any]
    inputs: tuple[str, ...] = ()
    local: bool = True  # computes itself (False: mostly waits on a subprocess)
    rebuild: Rebuild | None = None  # set: a local stage may compute in a worker process of its own
    # Expected wall time in seconds: only a scheduling hint (the longest remaining path of costs starts first,
    # see run_graph); results never depend on it. None: unknown (counts as 0).
    cost: float | None = None


class StageWorkerError(RuntimeError):
    """A stage's worker process failed, or wrote something other than the stage this process asked for."""


class Pipeline:
    """Runs named stages in order into ``out``; see the module docstring for the resume rules."""

    def __init__(self, out: str | Path, log: Callable[[str], None] = print):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.log = log
        self.results: dict[str, StageResult] = {}

    def run_all(self, stages: Sequence[Stage], jobs: int = 1, workers: bool = False) -> dict[str, StageResult]:
        """Run every stage once its inputs are done, up to ``jobs`` at once (see :func:`run_graph`).

        On a failure no new stage starts; running ones finish, then the first error is raised.
        """
        run_graph([(self, s) for s in stages], jobs=jobs, workers=workers)
        return self.results

    @staticmethod
    def _checked_manifest(folder: Path) -> dict | None:
        """A finished stage folder's manifest, if every file still matches its checksum."""
        manifest_file = folder / MANIFEST
        if not manifest_file.is_file():
            return None
        try:
            manifest = json.loads(manifest_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            return None
        if not isinstance(manifest, dict) or manifest.get("files") != folder_checksums(folder):
            return None
        return manifest

    def _valid(self, folder: Path, key: str) -> dict | None:
        manifest = self._checked_manifest(folder)
        return manifest if manifest is not None and manifest.get("key") == key else None

    def key(self, name: str, params: dict[str, Any], inputs: tuple[str, ...] = ()) -> str:
        """A stage's cache key: its parameters and the file digests of the stages it reads (run first)."""
        missing = [i for i in inputs if i not in self.results]
        if missing:
            raise RuntimeError(f"stage {name!r} needs {missing} to have run first")
        return _digest({"params": params, "inputs": {i: self.results[i].data.get("_key") for i in inputs}})

    def _take(self, name: str, manifest: dict, skipped: bool) -> StageResult:
        """Record the finished stage ``name`` (its checked ``manifest``) as this pipeline's result."""
        result = StageResult(name, self.out / name, skipped, manifest["wall_s"], manifest["summary"],
                             {**manifest["data"], "_key": manifest["files_digest"]})
        self.results[name] = result
        return result

    def _up_to_date(self, name: str, key: str) -> StageResult | None:
        manifest = self._valid(self.out / name, key)
        if manifest is None:
            return None
        self.log(f"[{name}] up to date, skipped ({manifest['wall_s']:.0f} s when run): {manifest['summary']}")
        return self._take(name, manifest, skipped=True)

    def adopt(self, name: str, files_digest: str) -> StageResult:
        """Take a stage another process has finished as this pipeline's result, after checking its files still
        match their checksums and their digest is ``files_digest`` (what that process recorded)."""
        manifest = self._checked_manifest(self.out / name)
        if manifest is None or manifest.get("files_digest") != files_digest:
            raise StageWorkerError(f"stage {name!r} in {self.out} is missing or changed since it finished")
        return self._take(name, manifest, skipped=True)

    def run_in_worker(self, stage: Stage) -> StageResult:
        """Run ``stage`` like :meth:`run`, but compute it in a worker process of its own that rebuilds it from
        ``stage.rebuild`` (:mod:`lerobot_safety.reproduce.worker`); its result is then checked and adopted here.

        The worker runs in :func:`~lerobot_safety.reproduce.launcher.stage_env` (this process's environment,
        offline) with this process's stdout and stderr (progress bars): forked from the launcher when
        :func:`run_graph` started one, else a fresh interpreter. Raises :class:`StageWorkerError` with the worker's
        traceback if it fails.
        """
        if stage.rebuild is None:
            raise ValueError(f"stage {stage.name!r} has no rebuild recipe: it can only run in this process")
        key = self.key(stage.name, stage.params, stage.inputs)
        done = self._up_to_date(stage.name, key)
        if done is not None:
            return done
        error_file = self.out / f".worker-{stage.name}.error"
        error_file.unlink(missing_ok=True)
        request = {"target": stage.rebuild.target, "kwargs": stage.rebuild.kwargs, "stage": stage.name, "key": key,
                   "inputs": {i: self.results[i].data["_key"] for i in stage.inputs}}
        argv = [json.dumps(request, default=str), str(error_file)]
        env = stage_env()
        launcher = current_launcher(env)
        if launcher is not None:  # a fork of a process that has imported LeRobot already (see launcher.py)
            code = launcher.call("lerobot_safety.reproduce.worker:main", ["lerobot_safety.reproduce.worker", *argv],
                                 env=env)
        else:
            code = subprocess.call([sys.executable, "-m", "lerobot_safety.reproduce.worker", *argv], env=env)
        if code != 0:
            detail = error_file.read_text() if error_file.is_file() else "(it wrote no traceback)"
            error_file.unlink(missing_ok=True)
            raise StageWorkerError(f"stage {stage.name!r} failed in its worker process (exit {code}):\n{detail}")
        manifest = self._valid(self.out / stage.name, key)
        if manifest is None:
            raise StageWorkerError(f"the worker of stage {stage.name!r} finished but left no valid result for the "
                                   "key this process expects")
        self.log(f"[{stage.name}] done in {manifest['wall_s']:.0f} s (worker process): {manifest['summary']}")
        return self._take(stage.name, manifest, skipped=False)

    def run(
        self,
        name: str,
        fn: Callable[[Path], tuple[str, dict[str, Any]]],
        params: dict[str, Any],
        inputs: tuple[str, ...] = (),
    ) -> StageResult:
        """Run ``fn(tmp_folder) -> (one-line summary, json-able data)`` unless a valid result exists."""
        final = self.out / name
        key = self.key(name, params, inputs)
        done = self._up_to_date(name, key)
        if done is not None:
            return done
        partial = self.out / f".partial-{name}"
        if final.exists() or final.is_symlink():
            _check_own_stage(final)
        for stale in (partial, final):
            if stale.is_symlink() or stale.is_file():
                stale.unlink()
            elif stale.exists():
                shutil.rmtree(stale)
        partial.mkdir(parents=True)
        start = time.perf_counter()
        summary, data = fn(partial)
        wall = time.perf_counter() - start
        _relocate_text(partial, final)
        summary, data = _relocated(summary, partial, final), _relocated(data, partial, final)
        files = folder_checksums(partial)
        files_digest = _digest(files)
        (partial / MANIFEST).write_text(json.dumps(
            {"key": key, "params": params, "inputs": list(inputs), "files": files, "files_digest": files_digest,
             "wall_s": wall, "summary": summary, "data": data}, indent=2, default=str))
        partial.rename(final)
        self.log(f"[{name}] done in {wall:.0f} s: {summary}")
        result = StageResult(name, final, False, wall, summary, {**data, "_key": files_digest})
        self.results[name] = result
        return result


def run_graph(nodes: Sequence[tuple[Pipeline, Stage]], jobs: int = 1, workers: bool = False) -> None:
    """Run the stages of one or several pipelines as one graph (``lerobot-safety reproduce all``).

    A stage's inputs name stages of its own pipeline. Stages whose inputs are done start as soon as a slot
    is free, up to ``jobs`` at once. With ``workers``, a ``local`` stage that has a :class:`Rebuild` recipe
    computes in a worker process of its own and may overlap other stages of any kind; the other ``local``
    stages compute in this process and never overlap each other, whichever pipeline they belong to, so
    global RNG state and torch threads are theirs alone.
    On a failure no new stage starts; running ones finish, then the first error is raised.
    """
    for pipeline in {id(p): p for p, _ in nodes}.values():
        own = [s for p, s in nodes if p is pipeline]
        names = [s.name for s in own]
        unknown = {i for s in own for i in s.inputs} - set(names) - set(pipeline.results)
        if unknown or len(set(names)) != len(names):
            raise ValueError(f"bad pipeline graph in {pipeline.out}: unknown inputs {sorted(unknown)} or duplicate "
                             "stage names")
    # Ready stages start in order of how much work waits on them: first the longest path of stage costs from the
    # stage to the end of its pipeline (its critical path), then the number of its transitive dependents (ties
    # keep the given order), so that e.g. a second study's dataset starts before the first study's last
    # trainings, and a long evaluation before short ones.
    order = {}
    for pipeline in {id(p): p for p, _ in nodes}.values():
        own = [s for q, s in nodes if q is pipeline]
        paths, counts = _critical_paths(own), _dependent_counts(own)
        order[id(pipeline)] = {name: (paths[name], counts[name]) for name in counts}
    pending = sorted(nodes, key=lambda n: tuple(-x for x in order[id(n[0])][n[1].name]))
    running: dict[Future, tuple[Pipeline, Stage]] = {}
    error: BaseException | None = None
    slots = max(1, jobs)
    # Worker stages and trainings start from one launcher process that imports LeRobot once (launcher.py).
    launch = workers and any(s.local and not _here(s, workers) for _, s in nodes)
    with launcher_serving() if launch else nullcontext(), ThreadPoolExecutor(max_workers=slots) as pool:
        while pending or running:
            if error is None:
                for node in [(p, s) for p, s in pending if all(i in p.results for i in s.inputs)]:
                    if len(running) >= slots:
                        break
                    pipeline, stage = node
                    if _here(stage, workers) and any(_here(s, workers) for _, s in running.values()):
                        continue
                    pending.remove(node)
                    if stage.local and not _here(stage, workers):
                        running[pool.submit(pipeline.run_in_worker, stage)] = node
                    else:
                        running[pool.submit(pipeline.run, stage.name, stage.fn, stage.params, stage.inputs)] = node
            if not running:
                if error is None and pending:
                    raise RuntimeError(f"pipeline stuck: {[s.name for _, s in pending]} wait on stages that never ran")
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                running.pop(future)
                if future.exception() is not None and error is None:
                    error = future.exception()
    if error is not None:
        raise error


def _here(stage: Stage, workers: bool) -> bool:
    """Whether ``stage`` computes in this process (and so may not overlap another one that does)."""
    return stage.local and not (workers and stage.rebuild is not None)


def _children(stages: Sequence[Stage]) -> dict[str, set[str]]:
    """Per stage, the stages that read it directly."""
    children: dict[str, set[str]] = {s.name: set() for s in stages}
    for s in stages:
        for i in s.inputs:
            if i in children:
                children[i].add(s.name)
    return children


def _critical_paths(stages: Sequence[Stage]) -> dict[str, float]:
    """Per stage, the largest sum of :attr:`Stage.cost` along a path from it through the stages that need it."""
    children = _children(stages)
    cost = {s.name: float(s.cost or 0.0) for s in stages}
    paths: dict[str, float] = {}

    def path(name: str) -> float:
        if name not in paths:
            paths[name] = cost[name] + max((path(c) for c in children[name]), default=0.0)
        return paths[name]

    return {name: path(name) for name in children}


def _dependent_counts(stages: Sequence[Stage]) -> dict[str, int]:
    """Per stage, the number of stages that need it directly or indirectly."""
    children = _children(stages)

    def below(name: str, seen: set[str]) -> set[str]:
        for child in children[name] - seen:
            seen.add(child)
            below(child, seen)
        return seen

    return {name: len(below(name, set())) for name in children}


class ForeignFolderError(FileExistsError):
    """Something that is not one of the pipeline's own stages is where a stage must be written."""


def _check_own_stage(path: Path) -> None:
    """Raise unless ``path`` is a stage folder this pipeline wrote (it carries a stage manifest).

    A stage is recomputed by deleting its old folder; anything else in its place (a user's data, a folder
    that only happens to be named like a stage) is never deleted.
    """
    manifest = path / MANIFEST
    own = False
    if path.is_dir() and not path.is_symlink() and manifest.is_file():
        try:
            own = {"key", "files", "files_digest"} <= set(json.loads(manifest.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
            own = False
    if not own:
        raise ForeignFolderError(
            f"{path} is in the way of the stage {path.name!r} but is not one of this pipeline's stages "
            f"(no stage {MANIFEST}): refusing to delete it. Move it away or choose another --out."
        )


_TEXT_SUFFIXES = {".md", ".json", ".txt", ".log", ".csv"}


def _relocate_text(partial: Path, final: Path) -> None:
    """Rewrite mentions of the stage's temporary folder in its text outputs (reports, configs, logs) to
    the final folder it is about to become, so no file points at a path that will not exist."""
    old, new = str(partial), str(final)
    for file in partial.rglob("*"):
        if file.suffix in _TEXT_SUFFIXES and file.is_file():
            text = file.read_text(errors="surrogateescape")
            if old in text:
                file.write_text(text.replace(old, new), errors="surrogateescape")


def _relocated(value: Any, partial: Path, final: Path) -> Any:
    if isinstance(value, str):
        return value.replace(str(partial), str(final))
    if isinstance(value, dict):
        return {k: _relocated(v, partial, final) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_relocated(v, partial, final) for v in value)
    return value
