"""Sweeps: a base problem and axes to vary, expanded to a grid of cells and run as tasks on
Ray (a local ``ray.init()`` by default, ``address=`` for a cluster) or, without Ray, on local
processes.

A sweep file (TOML)::

    name = "riverswim-radii"
    base = "river-swim.toml"          # a problem file (relative to the sweep file) ...
    # [problem] ...                    # ... or the problem's tables inline

    [axes]
    "ambiguity.radius" = [0.0, 0.05, 0.1, 0.2]
    "mdp.seed" = { range = [0, 20] }   # range(0, 20)
    "solver.algorithm" = ["ppi", "robust-vi"]
    "mdp" = [{ source = "river-swim", gamma = 0.9 }, { source = "machine-replacement", gamma = 0.9 }]

Each axis names a key of the problem's tables (dotted) or a whole table; the grid is their
cartesian product, in the order the axes are written. A cell is a full problem; its id is
the first 16 hex digits of the SHA-256 of its canonical JSON, so the same cell has the same id
in every run. Every finished cell is written atomically as ``cells/<id>.json`` (its row and
its full result document); ``results.parquet`` (or ``results.csv`` without pyarrow) is made
from those files, so a killed sweep rerun with ``resume=True`` skips finished cells and the
table holds every cell exactly once.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple

try:  # Python 3.11+
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    tomllib = None

#: Columns of the results table, in order.
COLUMNS = ["id", "status", "objective", "worst_case", "lower_bound", "gap", "iterations",
           "samples", "seconds", "seed", "algorithm", "message", "rrl_version", "spec"]


def _read_toml(path: Path) -> Dict[str, Any]:
    text = path.read_text()
    if tomllib is not None:
        return tomllib.loads(text)
    from . import _rrl  # noqa: PLC0415
    return json.loads(_rrl.toml_to_json(text))


def load(path) -> "Sweep":
    """Reads a sweep file."""
    path = Path(path)
    d = _read_toml(path)
    base: Dict[str, Any]
    if "base" in d:
        base_path = (path.parent / d["base"]).resolve()
        base = _read_toml(base_path)
        # Model files are relative to the base problem's folder.
        _absolute_paths(base, base_path.parent)
    else:
        base = d.get("problem", {})
        _absolute_paths(base, path.parent.resolve())
    return Sweep(base=base, axes=d.get("axes", {}), name=d.get("name", path.stem),
                 seeds=d.get("seeds"))


def _absolute_paths(problem: Dict[str, Any], folder: Path) -> None:
    mdp = problem.get("mdp", {})
    if isinstance(mdp, dict) and "path" in mdp and not os.path.isabs(mdp["path"]):
        mdp["path"] = str((folder / mdp["path"]).resolve())
    pol = problem.get("policy", {})
    if isinstance(pol, dict) and "start" in pol and not os.path.isabs(pol["start"]):
        pol["start"] = str((folder / pol["start"]).resolve())


def _values(v: Any) -> List[Any]:
    if isinstance(v, dict) and "range" in v:
        return list(range(*v["range"]))
    if isinstance(v, list):
        return v
    return [v]


def _set(problem: Dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    t = problem
    for p in parts[:-1]:
        t = t.setdefault(p, {})
    t[parts[-1]] = copy.deepcopy(value)


def cell_id(problem: Dict[str, Any]) -> str:
    """The stable id of a cell: SHA-256 of its canonical JSON, 16 hex digits."""
    text = json.dumps(problem, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Sweep:
    """A base problem (its tables as a dict) and axes ``{dotted key: [values]}``."""

    def __init__(self, base: Dict[str, Any], axes: Dict[str, Any], name: str = "sweep",
                 seeds: Optional[Any] = None):
        self.base = base
        self.axes = dict(axes)
        self.name = name
        if seeds is not None:
            self.axes["solver.seed"] = seeds

    def cells(self) -> List[Tuple[str, Dict[str, Any]]]:
        """Every cell of the grid as ``(id, problem tables)``, in grid order."""
        keys = list(self.axes)
        out = []
        for combo in itertools.product(*(_values(self.axes[k]) for k in keys)):
            p = copy.deepcopy(self.base)
            for k, v in zip(keys, combo):
                if isinstance(v, dict) and "." not in k and k in ("mdp", "ambiguity", "utility",
                                                                   "policy", "solver"):
                    p[k] = copy.deepcopy(v)
                else:
                    _set(p, k, v)
            out.append((cell_id(p), p))
        return out


def run_cell(problem: Dict[str, Any]) -> Dict[str, Any]:
    """Solves one cell (in a worker): its row and its result document. Bad input and solver
    errors become the row's status; nothing is raised."""
    import rrl  # noqa: PLC0415 (in the worker)
    row: Dict[str, Any] = {"id": cell_id(problem), "spec": json.dumps(problem, sort_keys=True),
                           "rrl_version": rrl.__version__}
    hook = os.environ.get("RRL_SWEEP_TEST_CRASH")
    if hook:  # test hook: the first worker to reach this cell dies (the retry must succeed)
        cell, marker = hook.split(":", 1)
        if cell == row["id"] and not os.path.exists(marker):
            Path(marker).write_text("crashed once")
            os._exit(17)
    try:
        result = rrl.Problem.from_dict(problem).solve(keep_history=False)
    except rrl.InputError as e:
        row.update(status="bad-input", message=str(e))
        return {"row": row, "result": None}
    except rrl.SolverError as e:
        row.update(status="error", message=str(e))
        return {"row": row, "result": None}
    doc = json.loads(result.to_json())
    row.update(status=result.status, objective=result.objective, worst_case=result.worst_case,
               lower_bound=result.lower_bound, gap=result.gap, iterations=result.iterations,
               samples=result.samples, seconds=result.seconds, seed=result.seed,
               algorithm=result.algorithm, message=result.message)
    return {"row": row, "result": doc}


def run_and_write(args: Tuple[Dict[str, Any], Optional[str]]) -> Dict[str, Any]:
    """A worker task: :func:`run_cell`, its payload written atomically to ``cells_dir`` by
    the worker itself when one is given (the driver then only gets the row, not the result
    document, which is large for large models)."""
    problem, cells_dir = args
    payload = run_cell(problem)
    if cells_dir is None:
        return payload
    _write_atomic(Path(cells_dir) / f"{payload['row']['id']}.json", json.dumps(payload))
    return {"row": payload["row"], "written": True}


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _progress(total: int, quiet: bool):
    if quiet:
        return None
    try:
        from tqdm.auto import tqdm  # noqa: PLC0415
        return tqdm(total=total, unit="cell")
    except ImportError:
        return None


def run(sweep: Sweep, out, *, resume: bool = False, engine: str = "auto",
        workers: Optional[int] = None, address: Optional[str] = None,
        quiet: bool = False) -> List[Dict[str, Any]]:
    """Runs every cell not already finished in ``out`` (with ``resume``; otherwise ``out``
    must not hold another sweep's cells) and returns the table's rows in grid order.

    ``engine``: ``"ray"`` (tasks on Ray, retried when a worker dies), ``"local"`` (a pool of
    local processes) or ``"auto"`` (Ray when it is installed). ``workers`` defaults to the
    machine's cores. Workers write their cells' files themselves; with ``address`` (a
    cluster, whose workers need not share this folder) they return them to the driver.
    """
    out = Path(out)
    cells_dir = out / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    cells = sweep.cells()
    done = {p.stem for p in cells_dir.glob("*.json")}
    if done and not resume:
        raise FileExistsError(f"{out}: holds finished cells; pass resume=True (--resume) to "
                              "continue that sweep, or use another folder")
    todo = [(i, p) for i, p in cells if i not in done]
    workers = workers or os.cpu_count() or 1
    bar = _progress(len(cells), quiet)
    if bar is not None:
        bar.update(len(cells) - len(todo))

    def finished(payload: Dict[str, Any]) -> None:
        cid = payload["row"]["id"]
        if not payload.get("written"):
            _write_atomic(cells_dir / f"{cid}.json", json.dumps(payload))
        if bar is not None:
            bar.update(1)
        elif not quiet:
            print(f"  cell {cid}: {payload['row']['status']}", file=sys.stderr)

    if todo:
        use_ray = engine == "ray" or (engine == "auto" and _has_ray())
        where = None if address else str(cells_dir.resolve())
        tasks = [(i, (p, where)) for i, p in todo]
        if use_ray:
            _run_ray(tasks, workers, address, out, finished, run_and_write)
        else:
            _run_local(tasks, workers, finished, run_and_write)
    if bar is not None:
        bar.close()
    rows = []
    for cid, _ in cells:
        payload = json.loads((cells_dir / f"{cid}.json").read_text())
        rows.append(payload["row"])
    write_table(rows, out)
    return rows


def _has_ray() -> bool:
    try:
        import ray  # noqa: F401, PLC0415
        return True
    except ImportError:
        return False


def _single_threaded() -> None:
    """A local worker's start: before its first solve starts the Rust thread pool."""
    os.environ["RAYON_NUM_THREADS"] = "1"


def _run_local(todo, workers, finished, task) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: PLC0415
    import multiprocessing as mp  # noqa: PLC0415
    ctx = mp.get_context("spawn")
    # One Rust thread per worker, set in the workers (not in the caller's own environment).
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                             initializer=_single_threaded) as pool:
        futures = {pool.submit(task, p): i for i, p in todo}
        for f in as_completed(futures):
            try:
                finished(f.result())
            except Exception as e:  # a crashed worker: record it, go on
                cid = futures[f]
                finished({"row": {"id": cid, "status": "error", "message": repr(e)},
                          "result": None})


def _run_ray(todo, workers, address, out: Path, finished, task) -> None:
    import ray  # noqa: PLC0415
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    started = False
    temp = None
    if not ray.is_initialized():
        env = {"RAYON_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
        if "RRL_SWEEP_TEST_CRASH" in os.environ:
            env["RRL_SWEEP_TEST_CRASH"] = os.environ["RRL_SWEEP_TEST_CRASH"]
        kwargs: Dict[str, Any] = dict(include_dashboard=False, log_to_driver=False,
                                      runtime_env={"env_vars": env})
        if address:
            ray.init(address=address, **kwargs)
        else:
            # Ray's session files in a fresh folder (not the shared defaults), every listener
            # on the loopback address (with this variable unset Ray's servers listen on every
            # interface; checked with `ss -ltnp`).
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
            temp = Path(tempfile.mkdtemp(prefix="rrl-ray-")).resolve()
            ray.init(num_cpus=workers, _temp_dir=str(temp),
                     _node_ip_address="127.0.0.1", **kwargs)
        started = True
    try:
        remote = ray.remote(max_retries=3, retry_exceptions=False)(task)
        pending = {remote.remote(p): i for i, p in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            cid = pending.pop(ref)
            try:
                finished(ray.get(ref))
            except Exception as e:  # retries spent: record the failure, go on
                finished({"row": {"id": cid, "status": "error", "message": repr(e)},
                          "result": None})
    finally:
        if started:
            ray.shutdown()
        if temp is not None:
            import shutil  # noqa: PLC0415
            shutil.rmtree(temp, ignore_errors=True)


def write_table(rows: List[Dict[str, Any]], out: Path) -> Path:
    """``results.parquet`` (pyarrow) or ``results.csv``, written atomically."""
    table = [{c: r.get(c) for c in COLUMNS} for r in rows]
    try:
        import pyarrow as pa  # noqa: PLC0415
        import pyarrow.parquet as pq  # noqa: PLC0415
    except ImportError:
        path = out / "results.csv"
        fd, tmp = tempfile.mkstemp(prefix=".results.", dir=out)
        with os.fdopen(fd, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(table)
        os.replace(tmp, path)
        return path
    path = out / "results.parquet"
    fd, tmp = tempfile.mkstemp(prefix=".results.", dir=out)
    os.close(fd)
    schema = pa.schema([(c, pa.string() if c in ("id", "status", "algorithm", "message",
                                                   "rrl_version", "spec") else
                         (pa.int64() if c in ("iterations", "samples", "seed") else pa.float64()))
                        for c in COLUMNS])
    pq.write_table(pa.Table.from_pylist(table, schema=schema), tmp)
    os.replace(tmp, path)
    return path


def read_table(out) -> List[Dict[str, Any]]:
    """The rows of a sweep's results table."""
    out = Path(out)
    if (out / "results.parquet").exists():
        import pyarrow.parquet as pq  # noqa: PLC0415
        return pq.read_table(out / "results.parquet").to_pylist()
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))
