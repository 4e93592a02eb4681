"""Run a dataset: resume, worker processes recycled every N objects, per-object timeouts, error log.

The parent process is the only writer of ``manifest.jsonl`` and ``errors.jsonl``. Workers are spawned
processes (Blender, Mitsuba and EGL state stay out of the parent) that build objects one at a time and
report back over a pipe; a worker that crashes or exceeds the timeout is killed and replaced, and its object
is recorded as failed. The Ray backend runs one task per object with the same bookkeeping.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import shutil
import time
import traceback
from multiprocessing.connection import Connection, wait
from pathlib import Path

from tqdm import tqdm

from polysense.core import dataset_format as fmt
from polysense.generator.config import GenerateConfig, config_from_json
from polysense.generator.sources import SourceItem, resolve_source


@dataclasses.dataclass
class RunSummary:
    done: list[str]
    skipped: list[str]
    failed: list[dict]
    seconds: float
    warnings: list[str] = dataclasses.field(default_factory=list)
    """Per object and view: RGB views with more than 2 % of the foreground clipped (``meta.json`` "exposure")."""


def _error_record(item: SourceItem, error: str, detail: str = "") -> dict:
    return {
        "uid": item.uid,
        "file": item.path or f"procedural:{item.uid}",
        "error": error,
        "detail": detail[-4000:],
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def _clean_inherited_sys_path() -> None:
    """Drop the ``bpy/<version>/scripts/...`` entries a parent that imported bpy passes to spawned children.

    With them on sys.path, ``import bpy`` in the child finds Blender's inner ``bpy`` package instead of the
    ``bpy`` module and fails with "No module named '_bpy'"."""
    import re
    import sys

    sys.path[:] = [p for p in sys.path if not re.search(r"[/\\]bpy[/\\]\d+\.\d+[/\\]scripts", p)]


def _worker_main(conn: Connection, cfg_json: dict, root: str) -> None:
    """Worker loop: receive SourceItem dicts, build objects, send ("ok"|"error", payload)."""
    _clean_inherited_sys_path()
    from polysense.generator.object_pipeline import generate_object

    cfg = config_from_json(cfg_json)
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        item = SourceItem(**msg)
        try:
            rec = generate_object(item, cfg, Path(root), on_stage=lambda s: conn.send(("stage", s)))
            conn.send(("ok", rec))
        except Exception as exc:
            conn.send(("error", {"error": f"{type(exc).__name__}: {exc}", "detail": traceback.format_exc()}))


class _Worker:
    def __init__(self, ctx, cfg_json: dict, root: str):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, cfg_json, root), daemon=True)
        self.proc.start()
        child.close()
        self.jobs_done = 0
        self.item: SourceItem | None = None
        self.started = 0.0

    def assign(self, item: SourceItem) -> None:
        self.item, self.started = item, time.monotonic()
        self.conn.send(dataclasses.asdict(item))

    def stop(self, kill: bool = False) -> None:
        if kill:
            self.proc.kill()
        else:
            try:
                self.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self.proc.join(timeout=10)
            if self.proc.is_alive():
                self.proc.kill()
        self.proc.join(timeout=5)
        self.conn.close()


def pending_items(
    cfg: GenerateConfig, root: Path, staged: set[str] = frozenset()
) -> tuple[list[SourceItem], list[str]]:
    """(objects to build, uids already done: listed in the manifest, or ``staged`` for a shard)."""
    items = resolve_source(cfg.source, cfg.count, cfg.families)
    seen, unique = set(), []
    for it in items:  # the same file listed twice is one object
        if it.uid not in seen:
            seen.add(it.uid)
            unique.append(it)
    done = set() if cfg.overwrite else fmt.finished_uids(root) | set(staged)
    return [it for it in unique if it.uid not in done], [it.uid for it in unique if it.uid in done]


def run(cfg: GenerateConfig, progress: bool = True) -> RunSummary:
    """Generate every pending object of ``cfg`` into ``cfg.out``."""
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(root / ".tmp", ignore_errors=True)  # leftovers of a killed run are never complete
    fmt.write_json_atomic(root / "config.json", cfg.to_json())
    shards = None  # webdataset output: objects are built in shards.staging, then packed (webdataset_output.py)
    if cfg.output_format == "webdataset":
        from polysense.generator.webdataset_output import ShardWriter

        shards = ShardWriter(root, cfg.shard_size, cfg.overwrite)
    object_root = shards.staging if shards is not None else root
    todo, skipped = pending_items(cfg, root, shards.staged_uids() if shards is not None else set())
    t0 = time.perf_counter()
    done: list[str] = []
    failed: list[dict] = []
    warnings: list[str] = []
    bar = tqdm(total=len(todo) * cfg.views, unit="view", desc="generate", disable=not progress, dynamic_ncols=True)

    def on_ok(rec: dict) -> None:
        warnings.extend(f"{rec['uid']}: {w}" for w in rec.pop("clip_warnings", ()))
        if shards is not None:
            shards.add(rec)
        else:
            fmt.append_jsonl(root / "manifest.jsonl", rec)
        done.append(rec["uid"])
        bar.update(rec.get("views", cfg.views))

    def on_fail(item: SourceItem, error: str, detail: str = "") -> None:
        rec = _error_record(item, error, detail)
        fmt.append_jsonl(root / "errors.jsonl", rec)
        failed.append(rec)
        bar.update(cfg.views)
        bar.write(f"[polysense] {item.uid}: {error}")

    if cfg.run.backend == "ray":
        _run_ray(cfg, object_root, todo, on_ok, on_fail)
    elif cfg.run.workers <= 0:
        from polysense.generator.object_pipeline import generate_object

        for item in todo:
            try:
                stage = lambda s, u=item.uid: bar.set_postfix_str(f"{u}: {s}")  # noqa: E731
                on_ok(generate_object(item, cfg, object_root, on_stage=stage))
            except Exception as exc:
                on_fail(item, f"{type(exc).__name__}: {exc}", traceback.format_exc())
    else:
        _run_processes(cfg, object_root, todo, on_ok, on_fail, bar)
    if shards is not None:
        shards.close()
    bar.close()
    shutil.rmtree(root / ".tmp", ignore_errors=True)
    return RunSummary(done, skipped, failed, time.perf_counter() - t0, warnings)


def _run_processes(cfg, root, todo, on_ok, on_fail, bar) -> None:
    ctx = mp.get_context("spawn")
    cfg_json = cfg.to_json()
    queue = list(reversed(todo))
    workers = [_Worker(ctx, cfg_json, str(root)) for _ in range(min(cfg.run.workers, max(len(todo), 1)))]
    try:
        while queue or any(w.item is not None for w in workers):
            for i, w in enumerate(workers):
                if w.item is None and queue:
                    if w.jobs_done >= cfg.run.recycle_every or not w.proc.is_alive():
                        w.stop()
                        workers[i] = w = _Worker(ctx, cfg_json, str(root))
                    w.assign(queue.pop())
            busy = [w for w in workers if w.item is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=1.0)
            for i, w in enumerate(workers):
                if w.item is None:
                    continue
                if w.conn in ready:
                    try:
                        kind, payload = w.conn.recv()
                    except (EOFError, OSError):
                        kind, payload = "crash", None
                    if kind == "stage":
                        bar.set_postfix_str(f"{w.item.uid}: {payload}")
                        continue
                    item, w.item = w.item, None
                    w.jobs_done += 1
                    if kind == "ok":
                        on_ok(payload)
                    elif kind == "error":
                        on_fail(item, payload["error"], payload["detail"])
                    else:
                        on_fail(item, f"worker crashed (exit code {w.proc.exitcode})")
                        w.stop(kill=True)
                        workers[i] = _Worker(ctx, cfg_json, str(root))
                elif not w.proc.is_alive():
                    item, w.item = w.item, None
                    on_fail(item, f"worker crashed (exit code {w.proc.exitcode})")
                    workers[i] = _Worker(ctx, cfg_json, str(root))
                elif time.monotonic() - w.started > cfg.run.timeout_s:
                    item, w.item = w.item, None
                    on_fail(item, f"timed out after {cfg.run.timeout_s:.0f} s")
                    w.stop(kill=True)
                    workers[i] = _Worker(ctx, cfg_json, str(root))
    finally:
        for w in workers:
            w.stop(kill=w.item is not None)


#: Reruns of a Ray task whose worker process died (an exception inside the task is not retried: it is recorded).
RAY_RETRIES = 2


def _run_ray(cfg, root, todo, on_ok, on_fail) -> None:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("the ray backend needs Ray: pip install 'polysense[scale]'") from exc

    if not ray.is_initialized():
        ray.init(address=cfg.run.ray_address or None, include_dashboard=False, log_to_driver=False)

    # A worker that dies mid-object (SIGKILL, out of memory, a lost node) leaves only its .tmp folder; Ray reruns
    # the task on a fresh worker up to RAY_RETRIES times, then ray.get raises and the object goes to errors.jsonl.
    @ray.remote(num_cpus=1, max_calls=cfg.run.recycle_every, max_retries=RAY_RETRIES)
    def build(item_d: dict, cfg_json: dict, root_s: str):
        _clean_inherited_sys_path()
        from polysense.generator.object_pipeline import generate_object

        try:
            return "ok", generate_object(SourceItem(**item_d), config_from_json(cfg_json), Path(root_s))
        except Exception as exc:
            return "error", {"error": f"{type(exc).__name__}: {exc}", "detail": traceback.format_exc()}

    cfg_json = cfg.to_json()
    # Bounded in-flight tasks so the timeout clock starts when a task can actually run. The bound is the
    # cluster's CPU count, read on every turn (nodes may join or leave); available_resources() is not used: it
    # lags behind tasks that just finished, and read at the start it held a 2-CPU instance to one task at a time.
    queue = list(reversed(todo))
    refs: dict = {}
    while queue or refs:
        max_inflight = max(1, int(ray.cluster_resources().get("CPU", 1)))
        while queue and len(refs) < max_inflight:
            it = queue.pop()
            refs[build.remote(dataclasses.asdict(it), cfg_json, str(root))] = (it, time.monotonic())
        ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
        for ref in ready:
            item, _t = refs.pop(ref)
            try:
                kind, payload = ray.get(ref)
            except Exception as exc:  # worker died
                on_fail(item, f"ray task failed: {type(exc).__name__}: {exc}")
                continue
            if kind == "ok":
                on_ok(payload)
            else:
                on_fail(item, payload["error"], payload["detail"])
        now = time.monotonic()
        for ref, (item, started) in list(refs.items()):
            if now - started > cfg.run.timeout_s:
                ray.cancel(ref, force=True)
                refs.pop(ref)
                on_fail(item, f"timed out after {cfg.run.timeout_s:.0f} s")
