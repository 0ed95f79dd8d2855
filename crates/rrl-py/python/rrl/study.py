"""The robustness study robust-RL papers report: how a policy's return degrades when the real
kernel differs from the nominal one, for the nominal policy and robust policies trained at
several radii.

:func:`robustness` solves the nominal policy (no ambiguity) and a robust policy at each
training radius (the problem's set family, ``sa-rect-l1`` when it has none), then evaluates
every policy

(a) exactly under its worst kernel at each radius (robust policy evaluation), and
(b) under ``perturbations`` random kernels at each distance in ``distances``.

Random kernels (seeded, ``numpy.random.default_rng(seed)``): every row ``p = P(s, a, .)``
moves towards a point ``q`` drawn uniformly on the simplex (Dirichlet(1, ..., 1) over the
next states the set's support allows: all states, or the row's own with
``support = "nominal"``) by ``p' = p + t (q - p)`` with ``t = min(1, d / |q - p|_1)``, so that
``|p' - p|_1 = d`` unless the row cannot move that far towards ``q``. Each row's distance is
at most ``d``, which is what an sa-rectangular L1 set of radius ``d`` allows.

Returns are in the model's sense (rewards: larger is better; costs: smaller). Per policy and
distance the study reports the mean, the worst and the 5% quantile on the bad side (the 5%
lowest reward, or the 95% highest cost). Everything behind the figures is written as CSV.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

try:
    import tomllib
except ImportError:  # pragma: no cover
    tomllib = None


def _tables(problem) -> Dict[str, Any]:
    import rrl  # noqa: PLC0415
    text = problem.to_toml()
    if tomllib is None:  # pragma: no cover
        raise RuntimeError("the study needs Python 3.11's tomllib")
    return tomllib.loads(text)


def perturbed_kernel(P: np.ndarray, distance: float, rng: np.random.Generator,
                     nominal_support: bool = False) -> np.ndarray:
    """A random kernel at L1 distance at most ``distance`` from ``P`` (S, A, S), row by row
    (see the module's documentation)."""
    ns, na, _ = P.shape
    out = P.copy()
    if distance == 0:
        return out
    for s in range(ns):
        for a in range(na):
            p = P[s, a]
            if p.sum() == 0:  # an action the state does not offer
                continue
            allowed = p > 0 if nominal_support else np.ones(ns, dtype=bool)
            q = np.zeros(ns)
            q[allowed] = rng.dirichlet(np.ones(int(allowed.sum())))
            gap = np.abs(q - p).sum()
            t = 1.0 if gap <= distance else distance / gap
            out[s, a] = p + t * (q - p)
    return out


def _evaluate_kernels(payload: Dict[str, Any]) -> Dict[str, Any]:
    """A worker task: every policy's exact return under each given kernel."""
    import rrl  # noqa: PLC0415
    P_all = np.asarray(payload["kernels"])
    costs = np.asarray(payload["costs"])
    sense = payload["sense"]
    out = []
    for P in P_all:
        kw = {"cost": costs} if sense == "cost" else {"reward": costs}
        model = rrl.Model(P, gamma=payload["gamma"], initial=np.asarray(payload["initial"]),
                          available=payload["available"], **kw)
        problem = rrl.Problem(model)
        out.append([problem.evaluate(np.asarray(pi)).worst_case for pi in payload["policies"]])
    return {"row": {"id": payload["id"], "status": "converged"}, "returns": out}


def robustness(problem, radii: Sequence[float], perturbations: int = 100,
               distances: Optional[Sequence[float]] = None, seed: int = 0, out=None,
               engine: str = "auto", workers: Optional[int] = None,
               quiet: bool = True) -> Dict[str, Any]:
    """Runs the study on ``problem`` (an :class:`rrl.Problem` with a linear utility, or a
    problem file's path or text) and, with ``out``, writes ``worst_case.csv``,
    ``perturbations.csv``, ``summary.json`` and the figures ``returns.png/svg`` and
    ``worst_case.png/svg``. Returns the numbers as a dict."""
    import rrl  # noqa: PLC0415
    if not isinstance(problem, rrl.Problem):
        problem = rrl.Problem.from_toml(problem)
    tables = _tables(problem)
    amb = tables.get("ambiguity", {})
    family = amb.get("set", "none")
    if family == "none":
        family = "sa-rect-l1"
    support = amb.get("support", "full")
    floor = amb.get("floor", 0.0)
    radii = [float(r) for r in radii]
    if distances is None:
        distances = sorted({0.0, *radii, 2 * max(radii)})
    distances = [float(d) for d in distances]

    def with_set(radius: Optional[float]) -> Dict[str, Any]:
        t = json.loads(json.dumps(tables))
        if radius is None:
            t["ambiguity"] = {"set": "none"}
        else:
            t["ambiguity"] = {"set": family, "radius": radius, "support": support,
                              "floor": floor}
        t.setdefault("solver", {})
        return t

    model = problem.model
    names = ["nominal"] + [f"robust {r:g}" for r in radii]
    trained = [0.0] + radii
    policies = []
    solved = []
    for radius in [None] + radii:
        r = rrl.Problem.from_dict(with_set(radius), model=model).solve(keep_history=False)
        if r.objective_sense not in ("reward", "cost"):
            raise rrl.InputError("the robustness study needs a linear utility")
        policies.append(r.policy)
        solved.append(r.objective)
    sense = model.sense
    better_is_larger = sense == "reward"
    # (a) Exact worst case of every policy at each radius (0: the nominal value).
    worst = np.zeros((len(policies), len(radii) + 1))
    for j, radius in enumerate([None] + radii):
        evaluator = rrl.Problem.from_dict(with_set(radius), model=model)
        for i, pi in enumerate(policies):
            worst[i, j] = evaluator.evaluate(pi).worst_case
    # (b) Random kernels at each distance, evaluated on the sweep engine.
    P, costs, mask = model.to_dense()
    rng = np.random.default_rng(seed)
    tasks = []
    per_task = max(1, min(perturbations, 25))
    for d in distances:
        kernels = [perturbed_kernel(P, d, rng, support == "nominal")
                   for _ in range(perturbations)]
        for k in range(0, perturbations, per_task):
            tasks.append({"id": f"d{d:g}-{k}", "distance": d,
                          "kernels": [K.tolist() for K in kernels[k:k + per_task]],
                          "costs": costs.tolist(), "sense": sense, "gamma": model.gamma,
                          "initial": model.initial.tolist(),
                          "available": None if mask is None else mask.tolist(),
                          "policies": [pi.tolist() for pi in policies]})
    results = _run_tasks(tasks, engine, workers, out, quiet)
    returns: Dict[float, List[List[float]]] = {d: [] for d in distances}
    for t, res in zip(tasks, results):
        returns[t["distance"]].extend(res["returns"])
    rows = []
    for d in distances:
        R = np.asarray(returns[d])  # kernels x policies
        for i, name in enumerate(names):
            x = R[:, i]
            q = np.quantile(x, 0.05 if better_is_larger else 0.95)
            rows.append({"policy": name, "trained_radius": trained[i], "distance": d,
                         "mean": float(x.mean()),
                         "worst": float(x.min() if better_is_larger else x.max()),
                         "q05": float(q), "q95": float(np.quantile(x, 0.95 if better_is_larger
                                                                   else 0.05)),
                         "n": int(len(x))})
    report = {"policies": names, "trained_radii": trained, "radii": radii,
              "solved_objective": solved, "sense": sense,
              "worst_case": {"radii": [0.0] + radii, "values": worst.tolist()},
              "perturbations": rows, "seed": seed, "family": family, "support": support}
    if out is not None:
        _write(Path(out), report)
    return report


def _run_tasks(tasks, engine, workers, out, quiet):
    from . import sweeps as sweep  # noqa: PLC0415
    if engine == "inline":
        return [_evaluate_kernels(t) for t in tasks]
    results: Dict[str, Any] = {}
    use_ray = engine == "ray" or (engine == "auto" and sweep._has_ray())
    folder = Path(out) if out is not None else Path(os.getcwd())
    folder.mkdir(parents=True, exist_ok=True)
    todo = [(t["id"], t) for t in tasks]

    def finished(payload):
        results[payload["row"]["id"]] = payload

    workers = workers or os.cpu_count() or 1
    if use_ray:
        sweep._run_ray(todo, workers, None, folder, finished, _evaluate_kernels)
    else:
        sweep._run_local(todo, workers, finished, _evaluate_kernels)
    missing = [t["id"] for t in tasks if "returns" not in results.get(t["id"], {})]
    if missing:
        raise RuntimeError(f"study tasks failed: {missing[:3]} ({results[missing[0]]})")
    return [results[t["id"]] for t in tasks]


def _write(out: Path, report: Dict[str, Any]) -> None:
    from . import _rrl  # noqa: PLC0415
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "perturbations.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(report["perturbations"][0]))
        w.writeheader()
        w.writerows(report["perturbations"])
    with open(out / "worst_case.csv", "w", newline="") as f:
        w = csv.writer(f)
        radii = report["worst_case"]["radii"]
        w.writerow(["policy", "trained_radius"] + [f"radius {r:g}" for r in radii])
        for name, tr, vals in zip(report["policies"], report["trained_radii"],
                                  report["worst_case"]["values"]):
            w.writerow([name, tr] + vals)
    (out / "summary.json").write_text(json.dumps(report, indent=2) + "\n")
    unit = "reward" if report["sense"] == "reward" else "cost"
    series = []
    for name in report["policies"]:
        rows = [r for r in report["perturbations"] if r["policy"] == name]
        series.append({"name": name, "x": [r["distance"] for r in rows],
                       "y": [r["mean"] for r in rows],
                       "lo": [min(r["q05"], r["q95"]) for r in rows],
                       "hi": [max(r["q05"], r["q95"]) for r in rows]})
    wc = []
    values = np.asarray(report["worst_case"]["values"])
    for j, r in enumerate(report["worst_case"]["radii"]):
        wc.append({"name": f"worst case at radius {r:g}", "x": report["trained_radii"],
                   "y": values[:, j].tolist()})
    for ext in ("png", "svg"):
        _rrl.plot_lines(str(out / f"returns.{ext}"),
                        "Return under random kernels (mean, 5%-95% band)",
                        "L1 distance of every row from the nominal kernel", f"return ({unit})",
                        series)
        _rrl.plot_lines(str(out / f"worst_case.{ext}"), "Worst-case return against training radius",
                        "training radius (0: nominal policy)", f"worst-case return ({unit})", wc)
