"""Tables and charts of ``polysense compare`` and its stability suite (from the per-run records).

Means: "all runs" counts a run without a score (crash, no model, empty output, no strict similarity) as 0;
"scored" averages the runs that have one. Seconds are means over all runs, failed ones included (time spent
failing is time spent). The Pareto front of the accuracy-vs-time chart is over every (method, views) point
scoring above 0: no other point is both faster and at least as accurate.
"""

from __future__ import annotations

import numpy as np

SCORE_COLUMNS = ("fscore@0.05", "fscore@0.02", "chamfer")


def _mean(vals) -> float | None:
    vals = [float(v) for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def _score(r: dict, kind: str, metric: str) -> float | None:
    s = r.get(kind)
    return None if s is None else s.get(metric)


def failure_reason(r: dict) -> str:
    """Why a run counts as a failure: its status, "no strict alignment", or "strict F@0.05 < 0.3"."""
    if r["status"] not in ("ok", "partial"):
        return r["status"]
    if r.get("strict") is None:
        return "no strict alignment"
    f = r["strict"].get("fscore@0.05")
    return "non-finite score" if f is None or not np.isfinite(f) else "strict F@0.05 < 0.3"


def aggregate(records: list[dict], key_fn) -> dict:
    """Rows keyed ``"a|b"`` for ``key_fn(record) = (a, b)``: counts, means of both scores, seconds."""
    groups: dict = {}
    for r in records:
        groups.setdefault(tuple(key_fn(r)), []).append(r)
    out = {}
    for k, rs in groups.items():
        row = {"runs": len(rs), "ok": sum(r["status"] in ("ok", "partial") for r in rs),
               "partial": sum(r["status"] == "partial" for r in rs),
               "scored": sum(r.get("strict") is not None for r in rs), "failures": sum(bool(r["failure"]) for r in rs)}  # fmt: skip
        for kind in ("strict", "icp"):
            for m in SCORE_COLUMNS:
                vals = [_score(r, kind, m) for r in rs]
                row[f"{kind}_{m}"] = _mean(vals)
                if m != "chamfer":
                    row[f"{kind}_{m}_all"] = _mean([0.0 if v is None else v for v in vals])
        row["seconds"] = _mean([r["seconds"] for r in rs])
        row["seconds_median"] = float(np.median([r["seconds"] for r in rs]))
        reasons: dict = {}
        for r in rs:
            if r["failure"]:
                reasons[failure_reason(r)] = reasons.get(failure_reason(r), 0) + 1
        row["failure_reasons"] = reasons
        out["|".join(str(x) for x in k)] = row
    return out


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _pivot(table: dict, methods, views, col: str, digits: int = 3) -> list[str]:
    lines = ["| method | " + " | ".join(f"{v} view{'s' if v > 1 else ''}" for v in views) + " |",
             "|---|" + "---:|" * len(views)]  # fmt: skip
    for m in methods:
        cells = [_fmt(table.get(f"{m}|{v}", {}).get(col), digits) for v in views]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def failure_cell(row: dict | None) -> str:
    return "–" if row is None else f"{row['failures']} / {row['runs']}"


def _runs_line(summary: dict) -> str:
    """How much of the table this invocation computed (the rest resumed from objects/*.json)."""
    runs = summary.get("runs", {})
    commits = ", ".join(f"{c} ({n} runs)" for c, n in summary.get("record_commits", {}).items())
    line = f"Records computed at commit {commits}. The methods' own time, summed over all runs: "
    line += f"{summary.get('method_seconds_total', 0):.0f} s."
    if runs.get("resumed"):
        line += (f" This invocation ran {runs.get('ran', 0)} runs and resumed {runs['resumed']} from objects/*.json "
                 f"(recorded by earlier invocations, same scoring settings), {summary['seconds_total']:.0f} s.")  # fmt: skip
    else:
        line += f" Wall time {summary['seconds_total']:.0f} s."
    return line


def compare_markdown(summary: dict, records: list[dict], methods, views) -> str:
    t = summary["by_method_views"]
    cfg = summary["config"]
    env = summary.get("environment", {})
    lines = [
        "# polysense compare",
        "",
        "```",
        summary.get("command", "polysense compare"),
        "```",
        "",
        f"Dataset `{cfg['dataset']}`, {summary['objects']} objects, views {list(views)} (the first n of polysense "
        f"eval's fixed permutation, seed {cfg['seed']}); {cfg['points']} GT mesh samples; one process, torch on "
        f"{cfg['threads']} thread(s); {env.get('cpus')} CPUs; numpy {env.get('numpy')}, torch {env.get('torch')}, "
        f"pycolmap {env.get('pycolmap')}. {_runs_line(summary)}",
        "",
        "**Strict** score: the prediction in its own frame, only the similarity its reference view fixes "
        "(Umeyama on the reference view's GT-foreground pixels for per-pixel methods; the GT camera of the "
        "reference view for the ball; the identity for GT-posed methods; view 0's camera + baseline scale for "
        "COLMAP), no ICP (`model/evaluation/strict_score.py`). **ICP** score: that similarity refined by "
        f"{cfg['icp_iters']} trimmed ICP iterations (polysense eval's alignment). F at tau x object size. "
        'Means over all runs count a run without a result as 0 (the "scored" columns of the full table '
        "leave them out).",
        "",
        "## Strict F@0.05 (all runs)",
        "",
        *_pivot(t, methods, views, "strict_fscore@0.05_all"),
        "",
        "## Strict F@0.02 (all runs)",
        "",
        *_pivot(t, methods, views, "strict_fscore@0.02_all"),
        "",
        "## ICP F@0.05 (all runs; today's alignment)",
        "",
        *_pivot(t, methods, views, "icp_fscore@0.05_all"),
        "",
        "## ICP F@0.02 (all runs)",
        "",
        *_pivot(t, methods, views, "icp_fscore@0.02_all"),
        "",
        "## Seconds per object (mean)",
        "",
        *_pivot(t, methods, views, "seconds", 2),
        "",
        "## Failures (n failed / n: crash, no result, empty / non-finite output, or strict F@0.05 < 0.3)",
        "",
        "| method | " + " | ".join(f"{v} view{'s' if v > 1 else ''}" for v in views) + " |",
        "|---|" + "---:|" * len(views),
    ]
    for m in methods:
        lines.append(f"| {m} | " + " | ".join(failure_cell(t.get(f"{m}|{v}")) for v in views) + " |")
    lines += ["", "Reasons:", ""]
    for m in methods:
        for v in views:
            row = t.get(f"{m}|{v}")
            if row and row["failure_reasons"]:
                reasons = ", ".join(f"{k} {n}" for k, n in sorted(row["failure_reasons"].items()))
                lines.append(f"- {m}, {v} view{'s' if v > 1 else ''}: {reasons}")
    lines += [
        "",
        "## Full table",
        "",
        "| method | views | runs | ok | partial | scored | failed | strict F@0.05 | strict F@0.02 | strict F@0.05 scored "
        "| ICP F@0.05 | ICP F@0.02 | strict Chamfer | s / object |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in methods:
        for v in views:
            r = t.get(f"{m}|{v}")
            if r is None:
                continue
            lines.append(
                f"| {m} | {v} | {r['runs']} | {r['ok']} | {r['partial']} | {r['scored']} | {r['failures']} | "
                f"{_fmt(r['strict_fscore@0.05_all'])} | {_fmt(r['strict_fscore@0.02_all'])} | {_fmt(r['strict_fscore@0.05'])} | "
                f"{_fmt(r['icp_fscore@0.05_all'])} | {_fmt(r['icp_fscore@0.02_all'])} | {_fmt(r['strict_chamfer'], 4)} | "
                f"{_fmt(r['seconds'], 2)} |"
            )
    lines += ["", "## Methods", ""]
    lines += [f"- `{m}`: {d}" for m, d in summary.get("methods", {}).items()]
    lines += [
        "",
        "Charts: `accuracy_vs_time.png`, `fscore_vs_views.png`. Records: `compare.json`, `objects/*.json`.",
        "",
    ]
    return "\n".join(lines)


def pareto_front(seconds: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices of the points no other point beats on both time (lower) and score (higher), by time."""
    order = np.lexsort((-score, seconds))
    front, best = [], -np.inf
    for i in order:
        if score[i] > best:
            front.append(int(i))
            best = score[i]
    return np.asarray(front, int)


def write_compare_charts(summary: dict, methods, views, out) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    t = summary["by_method_views"]
    colors = {m: plt.cm.tab10(i % 10) for i, m in enumerate(methods)}
    markers = dict(zip(sorted(views), "osD^vP*X"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, tau in zip(axes, ("0.05", "0.02")):
        xs, ys = [], []
        for m in methods:
            for v in views:
                r = t.get(f"{m}|{v}")
                if r is None or r["seconds"] is None:
                    continue
                x, y = max(r["seconds"], 1e-3), r[f"strict_fscore@{tau}_all"]
                ax.scatter([x], [y], color=colors[m], marker=markers[v], s=40, zorder=3,
                           label=m if v == views[0] else None)  # fmt: skip
                ax.annotate(str(v), (x, y), textcoords="offset points", xytext=(4, 3), fontsize=6, color=colors[m])
                xs.append(x)
                ys.append(y)
        scored = [i for i, y in enumerate(ys) if y > 0]  # a method without any result is not a trade-off
        if scored:
            sx, sy = np.asarray(xs)[scored], np.asarray(ys)[scored]
            idx = pareto_front(sx, sy)
            px, py = sx[idx], sy[idx]
            ax.step(px, py, where="post", color="k", lw=1, ls="--", zorder=2, label="Pareto front")
        ax.set(xscale="log", xlabel="seconds per object (log)", ylabel=f"strict F@{tau} (failures = 0)",
               title=f"accuracy vs time, strict F@{tau}", ylim=(0, 1.02))  # fmt: skip
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    fig.text(0.5, 0.065, "marker label = number of input views", ha="center", fontsize=7)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    fig.savefig(out / "accuracy_vs_time.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, tau in zip(axes, ("0.05", "0.02")):
        for m in methods:
            vs = [v for v in views if f"{m}|{v}" in t]
            if not vs:
                continue
            ax.plot(vs, [t[f"{m}|{v}"][f"strict_fscore@{tau}_all"] for v in vs], "-o", color=colors[m], label=m, ms=4)
            ax.plot(vs, [t[f"{m}|{v}"][f"icp_fscore@{tau}_all"] for v in vs], ":", color=colors[m], alpha=0.6, lw=1)
        ax.set(xscale="log", xlabel="input views", ylabel=f"F@{tau} (failures = 0)",
               title=f"F@{tau} vs views (solid strict, dotted after ICP)", ylim=(0, 1.02))  # fmt: skip
        ax.set_xticks(list(views), [str(v) for v in views])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fscore_vs_views.png", dpi=110)
    plt.close(fig)
