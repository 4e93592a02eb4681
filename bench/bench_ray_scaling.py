"""Ray backend scaling on one machine: the same procedural job with a local Ray instance of 1 and of 2 worker
CPUs, wall time, objects per second, speedup, and the load average around each run. Writes
``docs/bench_ray_scaling.md`` and ``docs/bench_ray_scaling.json``.

    python -m polysense.bench.bench_ray_scaling [--objects 12] [--resolution 64] [--workers 1 2] [--repeats 2]
        [--pause-pid-file /tmp/polysense_train.pid ...]

``--pause-pid-file`` names files holding the PIDs of other jobs on the machine: each such process and its
descendants are stopped (SIGSTOP) for the measurement and continued (SIGCONT) right after, also when the
benchmark fails or is interrupted; a detached watchdog continues them after ``--max-pause-s`` even if this
process is killed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from polysense.generator.config import GenerateConfig, RunConfig
from polysense.generator.cycles_render import CyclesConfig


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants, parents first."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop(0)
        if p not in out and Path(f"/proc/{p}").exists():
            out.append(p)
            todo += _children(p)
    return out


def _cmd(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()[:160]
    except OSError:
        return "?"


class Paused:
    """Stops the processes of ``pid_files`` (and their descendants) for the block; continues them on exit, on
    SIGTERM / SIGINT / SIGHUP, and from a detached watchdog after ``max_pause_s`` whatever happens here."""

    def __init__(self, pid_files: list[str], max_pause_s: float) -> None:
        self.pids: list[int] = []
        self.described: list[dict] = []
        for f in pid_files:
            try:
                pid = int(Path(f).read_text().split()[0])
            except (OSError, ValueError, IndexError):
                print(f"[bench] {f}: no PID file, nothing to pause")
                continue
            tree = _tree(pid)
            self.pids += [p for p in tree if p not in self.pids and p != os.getpid()]
            self.described.append({"pid_file": f, "pid": pid, "processes": [{"pid": p, "cmd": _cmd(p)} for p in tree]})
        self.max_pause_s = max_pause_s
        self.watchdog: subprocess.Popen | None = None
        self.seconds = 0.0

    def __enter__(self) -> Paused:
        if not self.pids:
            return self
        ids = " ".join(map(str, self.pids))
        self.watchdog = subprocess.Popen(
            ["sh", "-c", f"sleep {int(self.max_pause_s)}; kill -CONT {ids} 2>/dev/null"],
            start_new_session=True,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        self.t0 = time.monotonic()
        for p in self.pids:  # parents first: none spawns a new child while its children are being stopped
            try:
                os.kill(p, signal.SIGSTOP)
            except ProcessLookupError:
                pass
        print(f"[bench] paused {ids} (watchdog {self.watchdog.pid} continues them after {self.max_pause_s:.0f} s)")
        return self

    def _on_signal(self, signum, frame) -> None:
        raise SystemExit(f"signal {signum}")

    def resume(self) -> None:
        for p in self.pids:
            try:
                os.kill(p, signal.SIGCONT)
            except ProcessLookupError:
                pass
        if self.watchdog is not None:
            self.seconds = time.monotonic() - self.t0
            os.killpg(self.watchdog.pid, signal.SIGKILL)  # its own session: the shell and its sleep
            self.watchdog.wait()
            self.watchdog = None
            for s, h in self._old.items():
                signal.signal(s, h)
            print(f"[bench] continued {' '.join(map(str, self.pids))} after {self.seconds:.0f} s")

    def __exit__(self, *exc) -> None:
        self.resume()


def _job(out: Path, args, count: int) -> GenerateConfig:
    return GenerateConfig(
        out=str(out),
        count=count,
        views=args.views,
        resolution=args.resolution,
        samples=args.samples,
        write_glb=False,
        seed=args.seed,
        cycles=CyclesConfig(threads=1),
        run=RunConfig(backend="ray", timeout_s=600),
    )


def _measure(n_workers: int, pinned: bool, args, tmp: Path, rep: int) -> dict:
    """One timed run with a fresh local Ray instance of ``n_workers`` CPUs; ``pinned``: the instance (this
    process, so the raylet and every worker it starts) confined to the first ``n_workers`` cores."""
    import ray

    from polysense.generator import runner

    all_cores = os.sched_getaffinity(0)
    if pinned:
        os.sched_setaffinity(0, sorted(all_cores)[:n_workers])
    t = time.perf_counter()
    ray.init(num_cpus=n_workers, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t
    try:
        # warm-up: one object per worker (process start, imports, kernel loading), in a scratch dataset
        runner.run(_job(tmp / f"warm{n_workers}_{rep}_{pinned}", args, n_workers), progress=False)
        cfg = _job(tmp / f"run{n_workers}_{rep}_{pinned}", args, args.objects)
        load_before = os.getloadavg()
        t = time.perf_counter()
        summary = runner.run(cfg, progress=False)
        wall = time.perf_counter() - t
        load_after = os.getloadavg()
    finally:
        ray.shutdown()
        os.sched_setaffinity(0, all_cores)
    if summary.failed:
        raise RuntimeError(f"benchmark objects failed: {summary.failed}")
    n = len(summary.done)
    return {
        "workers": n_workers,
        "cores": n_workers if pinned else len(all_cores),
        "pinned": pinned,
        "repeat": rep,
        "objects": n,
        "ray_init_s": init_s,
        "wall_s": wall,
        "objects_per_s": n / wall,
        "views_per_s": n * args.views / wall,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=12)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument(
        "--affinity",
        nargs="+",
        choices=["free", "pinned"],
        default=["free", "pinned"],
        help="free: workers may use every core; pinned: N workers on N cores",
    )
    ap.add_argument("--pause-pid-file", action="append", default=[], help="stop this PID file's process meanwhile")
    ap.add_argument("--max-pause-s", type=float, default=540.0)
    ap.add_argument("--docs", default="docs")
    args = ap.parse_args(argv)
    try:
        import ray  # noqa: F401
    except ImportError:
        print("bench_ray_scaling needs Ray: pip install 'polysense[scale]'", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="polysense_ray_bench_"))
    rows = []
    load_idle_before = os.getloadavg()
    pause = Paused(args.pause_pid_file, args.max_pause_s)
    try:
        with pause:
            load_paused = os.getloadavg()
            for mode in args.affinity:
                for rep in range(args.repeats):
                    for n in args.workers:
                        rows.append(_measure(n, mode == "pinned", args, tmp, rep))
                    print(f"[bench] {rows[-1]}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = {(r["pinned"], r["repeat"]): r["wall_s"] for r in rows if r["workers"] == min(args.workers)}
    for r in rows:
        r["speedup"] = base[r["pinned"], r["repeat"]] / r["wall_s"]
        r["core_s_per_object"] = r["wall_s"] * r["cores"] / r["objects"]
        r["efficiency"] = r["speedup"] * min(args.workers) / r["workers"]
    job = _job(Path("<out>"), args, args.objects)
    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "job": {
            k: v
            for k, v in dataclasses.asdict(job).items()
            if k in ("count", "views", "resolution", "samples", "sensors")
        },
        "paused": pause.described,
        "paused_s": pause.seconds,
        "loadavg_before_pause": load_idle_before,
        "loadavg_at_pause_start": load_paused,
        "runs": rows,
    }
    cmd = "python -m polysense.bench.bench_ray_scaling " + " ".join(argv if argv is not None else sys.argv[1:])
    fmt_load = lambda la: " / ".join(f"{x:.2f}" for x in la)  # noqa: E731
    lines = [
        "# Ray scaling on one machine",
        "",
        f"`{cmd.strip()}` on {os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}), Ray"
        f" {__import__('ray').__version__}, local instance (`ray.init(num_cpus=N)`), one task per object"
        f" (`--run.backend ray`). Job: {args.objects} procedural objects, {args.views} views at {args.resolution}²,"
        f" {args.samples} spp, sensors {', '.join(job.sensors)}, `--cycles.threads 1`, no GLB. Each run follows a"
        " warm-up of one object per worker (process start and imports, not timed); Ray's start is timed apart."
        " *free*: the workers may use every core; *pinned*: the Ray instance (raylet and workers) is confined to"
        " as many cores as it has workers (`sched_setaffinity`). Speedup is against 1 worker of the same kind and"
        " repeat; core-s / object = wall × cores / objects.",
        "",
        "| cores | repeat | workers | objects | wall s | objects / s | views / s | speedup | efficiency |"
        " core-s / object | load avg before (1/5/15 min) | load avg after |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    lines += [
        f"| {'pinned: ' if r['pinned'] else 'free: '}{r['cores']} | {r['repeat']} | {r['workers']} | {r['objects']} |"
        f" {r['wall_s']:.1f} | {r['objects_per_s']:.3f} |"
        f" {r['views_per_s']:.2f} | {r['speedup']:.2f}× | {100 * r['efficiency']:.0f} % | {r['core_s_per_object']:.2f} |"
        f" {fmt_load(r['loadavg_before'])} | {fmt_load(r['loadavg_after'])} |"
        for r in rows
    ]
    init_s = ", ".join(f"{r['ray_init_s']:.1f}" for r in rows)
    lines += ["", f"`ray.init` took {init_s} s."]
    if pause.described:
        lines += [
            "",
            f"Other jobs on the machine were stopped (SIGSTOP) for the {pause.seconds:.0f} s of the measurement and"
            f" continued after it: "
            + "; ".join(
                f"{d['pid_file']} -> PID {d['pid']} and {len(d['processes']) - 1} descendants" for d in pause.described
            )
            + f". Load average before stopping them: {fmt_load(load_idle_before)}; the load average decays over"
            " minutes, so the 1-minute figure still counts them at the start of the first runs.",
        ]
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    (docs / "bench_ray_scaling.md").write_text("\n".join(lines) + "\n")
    (docs / "bench_ray_scaling.json").write_text(json.dumps(result, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
