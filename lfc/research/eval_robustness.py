"""`lfc eval --robustness`: the learners against the operator population (lfc/operators/).

    lfc eval --robustness [--seeds N] [--seed-base B] [--workers N | --cluster ADDRESS] [--teachers a,b]
                          [--learners a,b] [--costs 4d,7d] [--slips 0,0.1,0.2,0.3] [--out DIR] [--json]

Grid: operator x slip rate x learner x cost, seeds B..B+N-1 (default 100..139: the judging
seeds, never used to choose anything), 20 flights, filter on. The eq. 6 rows are
`eq6 --eq6-presses 3 --eq6-flip P` for P in 0.1, 0.2 (slip does not apply: their rows carry the
flip as slip_rate = null and teacher "eq6-flip-P") and `eq6-planted` (one wrong correction in a
flight of 1-3), beside the clean `eq6 --eq6-presses 3` that the planted row is compared with.
Each cell: learnt/n and the median flights (a failure counts as the flight limit). Writes
DIR/robustness.jsonl (one line per session), DIR/robustness.md (table) and DIR/robustness.png;
with --json the last stdout line is {"robustness": [{"teacher", "slip_rate", "learner", "cost",
"n", "learnt", "median_flights"}, ...]}.

Sessions are independent and stateless, so they run anywhere that can import lfc: local worker
processes by default, or with --cluster ADDRESS the workers of a running Dask distributed
scheduler (`dask scheduler`, then `dask worker ADDRESS` on each machine). Dask rather than Ray:
its client is a concurrent.futures Executor, so both paths share one loop; it is a pure-Python
wheel; and it starts on SSH hosts, Kubernetes or an HPC batch queue (dask-jobqueue), where a
researcher's cores are. Results come back in the grid's order either way, so a sweep's
robustness.jsonl is the same file on either.
"""
from __future__ import annotations

import json
import os
import statistics
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

MAX_FLIGHTS = 20
EQ6_PRESSES = 3
SIM_TEACHERS = ("sim", "rulefree", "altslips", "independent", "late", "early")
EQ6_ROWS = (("eq6", 0.0), ("eq6", 0.1), ("eq6", 0.2), ("eq6-planted", 0.0))


def _row(teacher: str, eq6_flip: float) -> str:
    """A grid row's name: the teacher, or "eq6-flip-P" for the eq6 teacher reversing a share P."""
    return f"eq6-flip-{eq6_flip:g}" if teacher == "eq6" else teacher


ROWS = SIM_TEACHERS + tuple(_row(name, flip) for name, flip in EQ6_ROWS)


@dataclass(frozen=True)
class Task:
    teacher: str
    slip_rate: float | None
    eq6_flip: float
    learner: str
    cost: str
    seed: int


def row_name(task: Task) -> str:
    return _row(task.teacher, task.eq6_flip)


def run_task(task: Task) -> dict:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from lfc.research.learn import run

    eq6_like = task.slip_rate is None
    summary, _ = run("paper", task.cost, 0.0 if eq6_like else task.slip_rate, True, task.seed, MAX_FLIGHTS,
                     teacher=task.teacher, eq6_presses=EQ6_PRESSES if eq6_like else 1, learner=task.learner,
                     eq6_flip=task.eq6_flip)
    return {"task": asdict(task), "row": row_name(task), "success": summary["success"],
            "flights": summary["iterations"], "theta": summary["theta"],
            "landing_error_m": summary["landing_error_m"], "wrong": summary.get("wrong_corrections")}


def grid(seeds, teachers, learners, costs, slips) -> list[Task]:
    """Sessions in the order of `teachers` (each with every learner), so a cut-short sweep has whole rows."""
    tasks = []
    for cost in costs:
        for t in teachers:
            for learner in learners:
                if t in SIM_TEACHERS:
                    tasks += [Task(t, s, 0.0, learner, cost, seed) for s in slips for seed in seeds]
                for name, flip in EQ6_ROWS:
                    if t == _row(name, flip):
                        tasks += [Task(name, None, flip, learner, cost, seed) for seed in seeds]
    return tasks


def cells(results: list[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        t = r["task"]
        groups.setdefault((r["row"], t["slip_rate"], t["learner"], t["cost"]), []).append(r)
    out = []
    for (row, slip, learner, cost), rs in groups.items():
        capped = [r["flights"] if r["success"] else MAX_FLIGHTS for r in rs]
        out.append({"teacher": row, "slip_rate": slip, "learner": learner, "cost": cost, "n": len(rs),
                    "learnt": sum(r["success"] for r in rs), "median_flights": float(statistics.median(capped))})
    return out


def planted_recovery(results: list[dict]) -> list[dict]:
    """Per learner and cost: planted sessions that learnt within 3 flights of the same seed's clean
    eq6 session (a clean session that failed counts as the flight limit)."""
    clean = {(r["task"]["learner"], r["task"]["cost"], r["task"]["seed"]): r for r in results
             if r["row"] == "eq6-flip-0"}
    out = []
    for learner, cost in sorted({(r["task"]["learner"], r["task"]["cost"]) for r in results}):
        rs = [r for r in results if r["row"] == "eq6-planted" and r["task"]["learner"] == learner
              and r["task"]["cost"] == cost and (learner, cost, r["task"]["seed"]) in clean]
        if not rs:
            continue
        extra = []
        for r in rs:
            c = clean[(learner, cost, r["task"]["seed"])]
            base = c["flights"] if c["success"] else MAX_FLIGHTS
            extra.append((r["flights"] if r["success"] else MAX_FLIGHTS + 1) - base)
        out.append({"learner": learner, "cost": cost, "n": len(rs),
                    "recovered_within_3": sum(r["success"] and e <= 3 for r, e in zip(rs, extra)),
                    "median_extra_flights": float(statistics.median(extra))})
    return out


def table(rows: list[dict]) -> str:
    lines = ["| teacher | slip | learner | cost | learnt/n | median flights |", "|---|---|---|---|---|---|"]
    for c in sorted(rows, key=lambda c: (c["cost"], c["teacher"], str(c["slip_rate"]), c["learner"])):
        lines.append(f"| {c['teacher']} | {c['slip_rate']} | {c['learner']} | {c['cost']} | "
                     f"{c['learnt']}/{c['n']} | {c['median_flights']:g} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({(c["teacher"], c["slip_rate"]) for c in rows}, key=lambda k: (k[0], str(k[1])))
    learners = sorted({c["learner"] for c in rows})
    costs = sorted({c["cost"] for c in rows})
    fig, axes = plt.subplots(len(costs), 1, figsize=(max(6, 0.5 * len(keys) * len(learners)), 3.5 * len(costs)),
                             squeeze=False)
    for ax, cost in zip(axes[:, 0], costs):
        width = 0.8 / len(learners)
        for j, learner in enumerate(learners):
            vals = []
            for k in keys:
                c = [c for c in rows if (c["teacher"], c["slip_rate"]) == k and c["learner"] == learner
                     and c["cost"] == cost]
                vals.append(c[0]["learnt"] / c[0]["n"] if c else 0.0)
            ax.bar([i + j * width for i in range(len(keys))], vals, width, label=learner)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(keys))])
        ax.set_xticklabels([f"{t}\n{s}" for t, s in keys], fontsize=7, rotation=60)
        ax.set_ylabel(f"{cost} learnt share")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


class ClusterError(RuntimeError):
    """The --cluster scheduler cannot be reached or used."""


def cluster_executor(address: str, timeout_s: float = 10.0):
    """(client, executor) of the Dask distributed scheduler at `address` (tcp://host:port)."""
    try:
        from distributed import Client
    except ImportError as err:
        raise ClusterError(f"--cluster needs Dask distributed (pip install 'lfc[cluster]'): {err}") from err
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as err:
        raise ClusterError(f"--cluster {address}: no Dask scheduler answered ({err})") from err
    return client, client.get_executor(pure=False)


def evaluate(seeds, workers: int, out: Path, teachers, learners, costs, slips, cluster: str | None = None) -> dict:
    tasks = grid(seeds, teachers, learners, costs, slips)
    client = None
    if cluster:
        client, pool = cluster_executor(cluster)
    elif workers > 1:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    else:
        pool = None
    out.mkdir(parents=True, exist_ok=True)
    results = []
    try:
        with open(out / "robustness.jsonl", "w") as fh:
            for r in (pool.map(run_task, tasks) if pool is not None else map(run_task, tasks)):
                results.append(r)
                fh.write(json.dumps(r) + "\n")
                fh.flush()
    finally:
        if pool is not None:
            pool.shutdown()
        if client is not None:
            client.close()
    rows = cells(results)
    summary = {"robustness": rows, "planted_recovery": planted_recovery(results),
               "seeds": [min(seeds), max(seeds)], "max_flights": MAX_FLIGHTS,
               "engine": f"dask {cluster}" if cluster else f"{workers} local processes"}
    (out / "robustness.md").write_text(table(rows) + "\n")
    try:
        plot(rows, out / "robustness.png")
    except ImportError as err:
        summary["plot"] = f"skipped: {err}"
    return summary
