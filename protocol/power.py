"""Power and robustness sweeps: many virtual studies in memory, on Dask distributed.

A *condition* is one point of the assumption axes (body, support rule, noise scale, effect); a
*cell* is a condition and a number of subjects N. For every condition the sweep draws ``cohorts``
replicate cohorts of ``max(N)`` virtual subjects (:mod:`protocol.virtual`: the study's own session
program, simulated plant, in-memory recording and per-subject analysis); the cohort of a cell with
N subjects is the first N subjects of each replicate (nested cohorts: a larger N adds subjects, it
does not draw new ones, so power curves are smoother in N than with fresh cohorts, and each cohort
on its own is a set of independent subjects).

Seeding: replicate ``r`` is a study whose seed is drawn from ``SeedSequence(seed, spawn_key=(r,))``;
its subject ``j`` has that study's streams of subject ``j`` (``subjects.cohort``), as in a recorded
study. The conditions share the replicates' seeds (common random numbers: a difference between
conditions is the conditions', not the draw's). Nothing depends on which worker ran a subject, or
in which order: the same seed gives the same numbers whatever the number of workers.

Per cohort, the statistics are ``analysis.stats.set_statistics`` on the (N, 5) table of mean
normalised EMG with the nominal f5d levels (the same pure function ``isotonic analyze`` reports),
with the mixed model, and ``analysis.stats.benchmark_statistics`` per constant-torque level. A test
is significant when its p is below ``alpha``: adjacent sets by their Holm-corrected one-tailed p,
the ANOVA by its Greenhouse-Geisser corrected p, the mixed model's slope by its one-tailed p (H1:
slope > 0, the design's direction, as the adjacent tests), the benchmark by its paired one-tailed p.
A mixed model that does not converge counts as not significant and is counted (``not_converged``);
a statistic that cannot be computed (None) counts as not significant.

On disk under ``out``: ``tasks/<condition>/r<replicate>-sub-<NN>.json`` (one per virtual subject,
written when it finishes: a stopped sweep resumes from them), ``sweep.json`` (the settings the
tasks depend on; a resumption with other settings is refused), ``power.json`` (the document),
``power.csv`` (one row per cell) and ``power.png`` (power curves).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

import numpy as np

from protocol.virtual import VirtualSpec
from subjects.errors import IsotonicError

__all__ = [
    "Condition", "SweepSettings", "TESTS", "replicate_seed", "sweep_tasks", "run_sweep", "cell_power",
    "power_document", "write_outputs", "task_path",
]

#: Test names of ``n_for_80`` (and the CSV's columns), in the order of the ``cells`` entries.
TESTS = ("adjacent_1", "adjacent_2", "adjacent_3", "adjacent_4", "anova", "mixed_slope", "benchmark_200", "benchmark_550")
BENCHMARK_LEVELS_N = (200.0, 550.0)
POWER_TARGET = 0.8


@dataclass(frozen=True)
class Condition:
    """One point of the assumption axes."""

    body: str
    support: str = "planner"
    noise_scale: float = 1.0
    effect: str = "design"

    @property
    def key(self) -> str:
        """Folder name of its tasks."""
        return f"{self.body}_{self.support}_noise{self.noise_scale:g}_{self.effect}"


@dataclass(frozen=True)
class SweepSettings:
    """What a sweep computes.

    Attributes
    ----------
    subjects : tuple of int
        Cohort sizes N (each at least 2).
    cohorts : int
        Replicate cohorts per cell.
    seed : int
        The sweep seed.
    conditions : tuple of Condition
    reps, practice : int
        Repetitions per set, practice repetitions (the paper: 10, 3).
    rest_s : float or None
        Fixed rest between sets (s); None: drawn 2-3 min as the paper.
    alpha : float
        Significance level.
    """

    subjects: tuple[int, ...]
    cohorts: int
    seed: int
    conditions: tuple[Condition, ...]
    reps: int = 10
    practice: int = 3
    rest_s: Optional[float] = None
    alpha: float = 0.05

    def __post_init__(self) -> None:
        if not self.subjects or any(not isinstance(n, int) or n < 2 for n in self.subjects):
            raise IsotonicError(f"--subjects must be whole numbers of at least 2 (the paired tests need 2), got {list(self.subjects)}")
        if self.cohorts < 1:
            raise IsotonicError(f"--cohorts must be at least 1, got {self.cohorts}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise IsotonicError(f"--seed must be a non-negative whole number, got {self.seed!r}")
        if not self.conditions:
            raise IsotonicError("a sweep needs at least one condition")
        if not 0 < self.alpha < 1:
            raise IsotonicError(f"--alpha must lie between 0 and 1, got {self.alpha}")

    @property
    def max_subjects(self) -> int:
        return max(self.subjects)

    def task_settings(self) -> dict[str, Any]:
        """What each task's result depends on beyond its condition and index (``sweep.json``)."""
        from protocol.planning import software_version

        return {"seed": self.seed, "reps": self.reps, "practice": self.practice, "rest_s": self.rest_s,
                "software_version": software_version()}


def replicate_seed(seed: int, replicate: int) -> int:
    """Study seed of replicate cohort ``replicate`` (0-based): 63 bits of ``SeedSequence(seed, spawn_key=(replicate,))``."""
    words = np.random.SeedSequence(seed, spawn_key=(replicate,)).generate_state(2, np.uint32)
    return int((int(words[0]) << 31) ^ int(words[1])) & ((1 << 63) - 1)


def sweep_tasks(settings: SweepSettings) -> list[tuple[Condition, int, VirtualSpec]]:
    """Every virtual subject of the sweep: (condition, replicate, spec), in a fixed order."""
    out = []
    for cond in settings.conditions:
        for r in range(settings.cohorts):
            s = replicate_seed(settings.seed, r)
            for j in range(1, settings.max_subjects + 1):
                out.append((cond, r, VirtualSpec(seed=s, subject_id=j, body=cond.body, support=cond.support,
                                                 noise_scale=cond.noise_scale, effect=cond.effect, reps=settings.reps,
                                                 practice=settings.practice, rest_s=settings.rest_s)))
    return out


def task_path(out: Path, cond: Condition, replicate: int, subject_id: int) -> Path:
    return Path(out) / "tasks" / cond.key / f"r{replicate:04d}-sub-{subject_id:02d}.json"


def _spec_dict(spec: VirtualSpec) -> dict[str, Any]:
    return asdict(spec)


def _digest(spec: VirtualSpec) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(_spec_dict(spec), sort_keys=True).encode()).hexdigest()[:16]


def _load_task(path: Path, spec: VirtualSpec) -> Optional[dict[str, Any]]:
    """A finished task's result, or None when absent or written for another spec (then redone)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if doc.get("spec") != _spec_dict(spec):
        return None
    return doc.get("result")


def _save_task(path: Path, spec: VirtualSpec, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"spec": _spec_dict(spec), "result": result}))
    os.replace(tmp, path)  # atomic: a stopped sweep leaves whole files or none


def _check_manifest(out: Path, settings: SweepSettings) -> None:
    path = Path(out) / "sweep.json"
    mine = settings.task_settings()
    if path.exists():
        try:
            was = json.loads(path.read_text())
        except ValueError:
            was = None
        if isinstance(was, dict):
            differ = [k for k in ("seed", "reps", "practice", "rest_s") if was.get(k) != mine[k]]
            if differ:
                raise IsotonicError(
                    f"{out} holds a sweep with other settings ({', '.join(f'{k} {was.get(k)!r}, now {mine[k]!r}' for k in differ)}); "
                    "use another --out, or the options of the first run"
                )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(mine, indent=1))


def _run_one(spec: VirtualSpec) -> dict[str, Any]:
    """A task on a worker (module level: it travels by reference)."""
    from protocol.virtual import virtual_subject
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # once per worker process (subjects.allocator): ~30 ms a subject
    return virtual_subject(spec)


def run_sweep(
    settings: SweepSettings,
    out: Path,
    *,
    workers: Optional[int] = None,
    scheduler: Optional[str] = None,
    progress: bool = True,
    stop_after: Optional[int] = None,
) -> dict[tuple[str, int, int], dict[str, Any]]:
    """Run every virtual subject of the sweep not yet on disk, on Dask; return all results.

    Parameters
    ----------
    settings : SweepSettings
    out : Path
        The sweep folder (``tasks/`` and ``sweep.json``).
    workers : int, optional
        Worker processes of the ``LocalCluster`` (default: the CPU count); ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) instead of a local cluster. The
        results are written by this process, so workers need no access to ``out``.
    progress : bool
        A rich progress bar on stderr.
    stop_after : int, optional
        Stop (as a Ctrl-C would) after this many tasks finished in this run: for tests of resuming.

    Returns
    -------
    dict
        ``(condition key, replicate, subject id) -> virtual_subject result``; partial when stopped.
    """
    out = Path(out)
    _check_manifest(out, settings)
    results: dict[tuple[str, int, int], dict[str, Any]] = {}
    todo: list[tuple[Condition, int, VirtualSpec]] = []
    for cond, r, spec in sweep_tasks(settings):
        got = _load_task(task_path(out, cond, r, spec.subject_id), spec)
        if got is None:
            todo.append((cond, r, spec))
        else:
            results[(cond.key, r, spec.subject_id)] = got
    if not todo:
        return results
    if workers is not None and workers < 1:
        raise IsotonicError(f"--workers must be at least 1, got {workers}")
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
                   console=Console(stderr=True), disable=not progress, transient=False)
    total = len(todo) + len(results)
    with _dask_client(workers, scheduler) as client, bar:
        from dask.distributed import as_completed

        task = bar.add_task("virtual subjects", total=total, completed=len(results))
        # Keys name the task, so a resubmission to a shared scheduler is the same task.
        keys = [f"isotonic-virtual-{c.key}-r{r}-sub{s.subject_id}-{_digest(s)}" for c, r, s in todo]
        futures = client.map(_run_one, [s for _, _, s in todo], key=keys, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        done = 0
        try:
            for fut in as_completed(futures):
                cond, r, spec = todo[index[fut.key]]
                res = fut.result()  # re-raises a worker's IsotonicError
                _save_task(task_path(out, cond, r, spec.subject_id), spec, res)
                results[(cond.key, r, spec.subject_id)] = res
                done += 1
                bar.update(task, advance=1)
                if stop_after is not None and done >= stop_after:
                    raise KeyboardInterrupt
        finally:
            client.cancel(futures)
    return results


class _dask_client:
    """A Dask client on a LocalCluster of ``workers`` single-threaded processes, or on ``scheduler``."""

    def __init__(self, workers: Optional[int], scheduler: Optional[str]) -> None:
        self.workers, self.scheduler = workers, scheduler
        self.cluster = self.client = None

    def __enter__(self):
        import logging

        from dask.distributed import Client, LocalCluster

        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise IsotonicError(f"cannot reach the Dask scheduler at {self.scheduler} ({exc}); check --scheduler") from None
            return self.client
        import dask

        n = self.workers or os.cpu_count() or 1
        # Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand memory back to the OS
        # sooner); a virtual subject allocates and frees arrays of a few MB all the time, and with
        # that threshold glibc returns and refetches them from the kernel: measured 0.86 instead of
        # 0.62 s of CPU per subject. Without it, a worker's first task keeps freed pages for reuse
        # (_run_one: subjects.allocator). The workers keep Dask's other settings (one BLAS thread).
        environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
        environ.pop("MALLOC_TRIM_THRESHOLD_", None)
        # One thread per worker: the simulation is single-threaded NumPy/numba; processes, not
        # threads, share the cores. No dashboard: nothing listens beyond the cluster's own ports.
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                        silence_logs=logging.ERROR, host="127.0.0.1")
        self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc: Any) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


# ----------------------------------------------------------------------------------------------
# Statistics per cell


@dataclass(frozen=True)
class CohortOutcome:
    """What one replicate cohort of a cell found (True: significant at alpha)."""

    adjacent: tuple[bool, bool, bool, bool]
    anova: bool
    mixed_slope: bool
    mixed_converged: bool
    benchmark: tuple[bool, bool]
    r2: Optional[float]


def _table(rows: Sequence[dict[str, Any]]) -> tuple[np.ndarray, list[str], list[float]]:
    """(n, k) mean normalised EMG, NaN where a subject lacks a set or was excluded; labels; nominal f5d."""
    levels: dict[str, float] = {}
    for row in rows:
        for s in row["sets"]:
            levels.setdefault(s["label"], s["f5d_N"])
    labels = sorted(levels, key=lambda k: (levels[k], k))
    table = np.full((len(rows), len(labels)), np.nan)
    for i, row in enumerate(rows):
        for s in row["sets"]:
            if s["mean_norm_emg"] is not None:
                table[i, labels.index(s["label"])] = s["mean_norm_emg"]
    return table, labels, [levels[k] for k in labels]


def cohort_outcome(rows: Sequence[dict[str, Any]], alpha: float) -> CohortOutcome:
    """Significance of every test for one cohort (rows: its subjects' `virtual_subject` results)."""
    from analysis.stats import benchmark_statistics, set_statistics

    table, labels, f5d = _table(rows)
    if len(labels) < 2:
        return CohortOutcome((False,) * 4, False, False, False, (False, False), None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # statsmodels' convergence chatter: converged is recorded
        st = set_statistics(table, f5d, labels, mixed_model=True)

    def sig(p: Optional[float]) -> bool:
        return p is not None and math.isfinite(p) and p < alpha

    adjacent = tuple(sig(q) for q in st.adjacent_p_holm)
    adjacent = (adjacent + (False,) * 4)[:4]
    m = st.mixed
    bench = []
    for level in BENCHMARK_LEVELS_N:
        got = [next((b for b in row["benchmark"] if math.isclose(b["f5d_N"], level, rel_tol=1e-6)), None) for row in rows]
        if not any(got):
            bench.append(False)
            continue
        bs = benchmark_statistics([b["rmsd_proposed"] if b else None for b in got], [b["rmsd_constant"] if b else None for b in got],
                                  [b["reduction"] if b else None for b in got])
        bench.append(sig(bs.test.p_one_tailed))
    return CohortOutcome(adjacent, sig(st.anova.p_corrected), bool(m.converged and sig(m.p_one_tailed)), bool(m.converged),
                         tuple(bench), st.fit.r2)


def cell_power(outcomes: Sequence[CohortOutcome]) -> dict[str, Any]:
    """Power of every test over a cell's cohorts (fractions), the R² distribution, non-convergence."""
    c = len(outcomes)
    frac = lambda xs: float(np.mean(xs)) if c else None  # noqa: E731
    r2 = np.array([o.r2 for o in outcomes if o.r2 is not None], dtype=float)
    return {
        "power_adjacent": [frac([o.adjacent[i] for o in outcomes]) for i in range(4)],
        "power_anova": frac([o.anova for o in outcomes]),
        "power_mixed_slope": frac([o.mixed_slope for o in outcomes]),
        "power_benchmark": [frac([o.benchmark[i] for o in outcomes]) for i in range(2)],
        "median_r2": float(np.median(r2)) if r2.size else None,
        "r2_quantiles": {q: float(np.quantile(r2, p)) for q, p in (("p05", 0.05), ("p25", 0.25), ("p75", 0.75), ("p95", 0.95))} if r2.size else None,
        "not_converged": int(sum(not o.mixed_converged for o in outcomes)),
        "cohorts": c,
    }


def _cell_tests(cell: dict[str, Any]) -> dict[str, Optional[float]]:
    return dict(zip(TESTS, [*cell["power_adjacent"], cell["power_anova"], cell["power_mixed_slope"], *cell["power_benchmark"]]))


def n_for_target(cells: Sequence[dict[str, Any]], target: float = POWER_TARGET) -> dict[str, Optional[int]]:
    """Smallest N of one condition's cells whose power reaches ``target``, per test (None: none does)."""
    out: dict[str, Optional[int]] = {}
    for test in TESTS:
        hits = [c["n_subjects"] for c in cells if (_cell_tests(c)[test] or 0.0) >= target]
        out[test] = min(hits) if hits else None
    return out


def power_document(settings: SweepSettings, results: dict[tuple[str, int, int], dict[str, Any]]) -> dict[str, Any]:
    """The ``isotonic power --json`` document from every task's result."""
    cells: list[dict[str, Any]] = []
    by_condition = []
    excluded = []
    for cond in settings.conditions:
        for r in range(settings.cohorts):
            for j in range(1, settings.max_subjects + 1):
                why = results[(cond.key, r, j)].get("excluded")
                if why:
                    excluded.append({"condition": cond.key, "replicate": r, "subject": f"sub-{j:02d}", "reason": why})
        mine = []
        for n in sorted(set(settings.subjects)):
            outcomes = []
            for r in range(settings.cohorts):
                rows = [results[(cond.key, r, j)] for j in range(1, n + 1)]
                outcomes.append(cohort_outcome(rows, settings.alpha))
            cell = {"n_subjects": n, "body": cond.body, "support": cond.support, "noise_scale": cond.noise_scale,
                    "effect": cond.effect, **cell_power(outcomes)}
            mine.append(cell)
        cells.extend(mine)
        by_condition.append({**asdict(cond), "n_for_80": n_for_target(mine)})
    return {
        "cells": cells,
        "n_for_80": by_condition[0]["n_for_80"],
        "n_for_80_by_condition": by_condition,
        "tests": {
            "adjacent_1..4": "paired one-tailed t-test of each adjacent pair of proposed sets, Holm-corrected over the four",
            "anova": "one-way repeated-measures ANOVA over the five sets, Greenhouse-Geisser corrected p",
            "mixed_slope": "REML mixed model EMG ~ f5d + (1 + f5d | subject), slope's one-tailed t test (df = subjects - 1); not converged = not significant",
            "benchmark_200/550": "paired one-tailed t-test of RMS deviation, proposed < constant torque, at 200 N and 550 N",
        },
        "alpha": settings.alpha,
        "power_target": POWER_TARGET,
        "cohorts": settings.cohorts,
        "seed": settings.seed,
        "nested_cohorts": "the cohort of N subjects is the first N virtual subjects of each replicate",
        "protocol": {"reps": settings.reps, "practice": settings.practice, "rest_s": settings.rest_s},
        "virtual_subjects": len(settings.conditions) * settings.cohorts * settings.max_subjects,
        "excluded_subjects": len(excluded),
        "excluded": excluded,
    }


# ----------------------------------------------------------------------------------------------
# Files


def write_outputs(doc: dict[str, Any], out: Path) -> dict[str, Path]:
    """``power.json``, ``power.csv`` and ``power.png`` under ``out``."""
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "power.json", "csv": out / "power.csv", "plot": out / "power.png"}
    paths["json"].write_text(json.dumps(doc, indent=1))
    with paths["csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["body", "support", "noise_scale", "effect", "n_subjects", "cohorts", *(f"power_{t}" for t in TESTS),
                    "median_r2", "not_converged"])
        for c in doc["cells"]:
            w.writerow([c["body"], c["support"], c["noise_scale"], c["effect"], c["n_subjects"], c["cohorts"],
                        *_cell_tests(c).values(), c["median_r2"], c["not_converged"]])
    _plot(doc, paths["plot"])
    return paths


def _plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = doc["n_for_80_by_condition"]
    fig, axes = plt.subplots(1, len(conds), figsize=(5.2 * len(conds), 4.2), squeeze=False, sharey=True)
    for ax, cond in zip(axes[0], conds):
        cells = [c for c in doc["cells"] if all(c[k] == cond[k] for k in ("body", "support", "noise_scale", "effect"))]
        n = [c["n_subjects"] for c in cells]
        for test in TESTS:
            ax.plot(n, [_cell_tests(c)[test] for c in cells], marker="o", label=test)
        ax.axhline(doc["power_target"], color="0.5", ls="--", lw=1)
        ax.axhline(doc["alpha"], color="0.7", ls=":", lw=1)
        ax.set_xlabel("subjects N")
        ax.set_title(f"{cond['body']}, {cond['support']}, noise x{cond['noise_scale']:g}, effect {cond['effect']}", fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"power ({doc['cohorts']} cohorts, alpha {doc['alpha']:g})")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
