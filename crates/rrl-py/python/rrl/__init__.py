"""rrl: robust reinforcement learning with general utility, from Python.

Five lines solve a robust problem at Rust speed::

    import rrl
    model = rrl.domains.river_swim(gamma=0.9)
    problem = rrl.Problem(model, ambiguity=rrl.SRectL1(0.1), utility=rrl.StateEntropy(),
                          solver=rrl.Algorithm2(k=200))
    result = problem.solve(certify=True)
    print(result.status, result.worst_case, result.gap)

Models come from numpy arrays (:class:`Model`), files (:meth:`Model.from_craam`,
:meth:`Model.from_npy`, :meth:`Model.from_json`), the built-in domains (:mod:`rrl.domains`) and
gymnasium's toy-text environments (:meth:`Model.from_gymnasium`). A problem is a model with an
ambiguity set, a utility (built in, or any object with ``value(lam)`` and ``gradient(lam)``),
a policy class and a solver; it mirrors the Rust ``ProblemSpec`` and the problem files
(:meth:`Problem.from_toml`, :meth:`Problem.to_toml`, :meth:`Problem.from_dict`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import _rrl, study
from ._rrl import InputError, SolverError

__all__ = [
    "Model", "Problem", "Result", "InputError", "SolverError", "reproduce", "sweep", "domains",
    "NoAmbiguity", "SaRectL1", "SRectL1", "SaRectLinf", "SRectLinf", "SaRectL2", "SRectL2",
    "SaRectKl", "Linear", "StateEntropy", "StateActionEntropy", "KlImitation", "Distance",
    "Constrained", "EntropyRegularized", "Sum", "Direct", "Softmax", "LogLinear", "PPI",
    "RobustVI", "RobustVIGS", "RobustMPI", "Algorithm1", "Algorithm2", "DoubleLoop",
    "__version__",
]

__version__ = _rrl.version()


def _tolist(x: Any) -> Any:
    """numpy arrays and tuples as nested lists of floats (for the specification)."""
    if isinstance(x, np.ndarray):
        return x.astype(float).tolist()
    if isinstance(x, (list, tuple)):
        return [_tolist(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


class Model:
    """A tabular MDP.

    ``Model(P, cost=... | reward=..., gamma=..., initial=None, available=None)``: ``P`` shaped
    (S, A, S); costs or rewards shaped (S, A), or (S, A, S) for costs on the transitions (they
    then move with the kernel under ambiguity, as in CRAAM); ``initial`` shaped (S,) (default
    uniform); ``available`` a 0/1 mask (S, A) of the actions each state offers.
    """

    def __init__(self, P=None, cost=None, reward=None, gamma: float = 0.9, initial=None,
                 available=None, *, _native=None):
        if _native is not None:
            self._m = _native
            return
        if (cost is None) == (reward is None):
            raise InputError("Model: give exactly one of cost= or reward=")
        sense = "cost" if cost is not None else "reward"
        values = cost if cost is not None else reward
        self._m = _rrl.Model.dense(P, values, sense, float(gamma), initial, available)

    @classmethod
    def from_transitions(cls, rows, n_states: int, n_actions: int, *, gamma: float,
                         sense: str = "cost", initial=None) -> "Model":
        """From a sparse list of transitions: rows ``(s, a, s', p, c)`` (an array (K, 5)); no
        dense (S, A, S) array is built. Rows for the same ``(s, a, s')`` add up; a pair without
        rows is an action its state does not offer."""
        return cls(_native=_rrl.Model.sparse(np.asarray(rows, dtype=float), int(n_states),
                                             int(n_actions), sense, float(gamma), initial))

    @classmethod
    def _source(cls, **table) -> "Model":
        return cls(_native=_rrl.Model.from_source(json.dumps(table)))

    @classmethod
    def from_craam(cls, path: Union[str, os.PathLike], gamma: float) -> "Model":
        """A CRAAM CSV file (``idstatefrom,idaction,idstateto,probability,reward``)."""
        return cls._source(source="craam", path=os.fspath(os.path.abspath(path)), gamma=gamma)

    @classmethod
    def from_npy(cls, folder: Union[str, os.PathLike], gamma: float) -> "Model":
        """A folder with ``P.npy`` and ``c.npy`` or ``r.npy`` (and optionally ``available.npy``)."""
        return cls._source(source="npy", path=os.fspath(os.path.abspath(folder)), gamma=gamma)

    @classmethod
    def from_json(cls, path: Union[str, os.PathLike], gamma: Optional[float] = None) -> "Model":
        """rrl's JSON model format."""
        table: Dict[str, Any] = {"source": "json", "path": os.fspath(os.path.abspath(path))}
        if gamma is not None:
            table["gamma"] = gamma
        return cls._source(**table)

    @classmethod
    def from_gymnasium(cls, env, gamma: float = 0.99) -> "Model":
        """A toy-text environment that exposes ``env.unwrapped.P`` (FrozenLake, Taxi,
        CliffWalking): ``P[s][a]`` lists ``(probability, next, reward, done)``.

        Rewards stay on their transitions, exactly. A transition marked ``done`` ends the
        episode: it goes to an absorbing copy of its next state (states ``S, S + 1, ...``, one
        per state some transition ends in, in the order of those states; reward 0 there), since
        gymnasium's own ``P`` does not make terminal states absorbing. Distinct copies keep, say,
        a hole and the goal apart, so nature cannot merge them. The initial distribution is the
        environment's ``initial_state_distrib`` (its start-state rule), 0 on the copies.
        """
        u = env.unwrapped
        table = u.P
        n = len(table)
        n_actions = max(len(table[s]) for s in range(n))
        ended = sorted({int(nxt) for s in range(n) for outs in table[s].values()
                        for prob, nxt, rew, done in outs if done and prob != 0})
        copy = {t: n + k for k, t in enumerate(ended)}
        rows: List[Tuple[float, float, float, float, float]] = []
        for s in range(n):
            for a, outcomes in table[s].items():
                for prob, nxt, rew, done in outcomes:
                    if prob == 0:
                        continue
                    target = copy[int(nxt)] if done else nxt
                    rows.append((s, a, target, float(prob), float(rew)))
        size = n + len(ended)
        for c in copy.values():
            for a in range(n_actions):
                rows.append((c, a, c, 1.0, 0.0))
        rho = np.zeros(size)
        start = getattr(u, "initial_state_distrib", None)
        if start is None:
            rho[:n] = 1.0 / n
        else:
            rho[:n] = np.asarray(start, dtype=float)
        return cls.from_transitions(np.array(rows, dtype=float), size, n_actions, gamma=gamma,
                                    sense="reward", initial=rho)

    @property
    def n_states(self) -> int:
        """Number of states."""
        return self._m.n_states

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return self._m.n_actions

    @property
    def gamma(self) -> float:
        """Discount factor."""
        return self._m.gamma

    @property
    def sense(self) -> str:
        """``"cost"`` or ``"reward"``."""
        return self._m.sense

    @property
    def initial(self) -> np.ndarray:
        """The initial distribution, shape (S,)."""
        return self._m.initial

    def to_dense(self) -> Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
        """``(P (S, A, S), costs or rewards (S, A) or (S, A, S), mask (S, A) or None)`` in the
        model's sense (builds the dense arrays: for small models)."""
        return self._m.to_dense()

    def __repr__(self) -> str:
        return f"Model({self.n_states} states, {self.n_actions} actions, gamma={self.gamma}, {self.sense})"


class _Domains:
    """The built-in domains (the same as a problem file's ``[mdp] source``)."""

    @staticmethod
    def river_swim(states: int = 6, gamma: float = 0.9) -> Model:
        """RiverSwim (reward sense)."""
        return Model._source(source="river-swim", states=states, gamma=gamma)

    @staticmethod
    def frozen_lake(map: Union[str, Sequence[str]] = "4x4", slippery: bool = True,
                    gamma: float = 0.9) -> Model:
        """FrozenLake as in gymnasium: ``"4x4"``, ``"8x8"`` or rows of S/F/H/G."""
        return Model._source(source="frozen-lake", map=map if isinstance(map, str) else list(map),
                             slippery=slippery, gamma=gamma)

    @staticmethod
    def garnet(states: int = 10, actions: int = 3, branching: Optional[int] = None,
               seed: int = 0, gamma: float = 0.9, sense: str = "cost") -> Model:
        """A seeded Garnet model."""
        t: Dict[str, Any] = dict(source="garnet", states=states, actions=actions, seed=seed,
                                 gamma=gamma, sense=sense)
        if branching is not None:
            t["branching"] = branching
        return Model._source(**t)

    @staticmethod
    def machine_replacement(gamma: float = 0.9) -> Model:
        """The machine-replacement model (reward sense)."""
        return Model._source(source="machine-replacement", gamma=gamma)

    @staticmethod
    def grid_world(gamma: float = 0.9) -> Model:
        """The 5x5 grid world (reward sense)."""
        return Model._source(source="grid-world", gamma=gamma)

    @staticmethod
    def inventory(gamma: float = 0.9, **keys) -> Model:
        """A single-item inventory (keys: capacity, max_demand, price, unit_cost,
        fixed_cost, holding_cost)."""
        return Model._source(source="inventory", gamma=gamma, **keys)

    @staticmethod
    def paper_appendix_a() -> Model:
        """The paper's Appendix-A model (10 states, 5 actions, gamma 0.95)."""
        return Model._source(source="paper-appendix-a")


domains = _Domains()


# Ambiguity sets ------------------------------------------------------------------------------

@dataclass
class _Set:
    radius: Any = 0.0
    support: str = "full"
    floor: float = 0.0
    _name = "none"

    def table(self) -> Dict[str, Any]:
        return {"set": self._name, "radius": _tolist(self.radius), "support": self.support,
                "floor": self.floor}


class NoAmbiguity(_Set):
    """The nominal kernel only."""
    _name = "none"

    def __init__(self):
        super().__init__(0.0)


class SaRectL1(_Set):
    """An L1 ball of ``radius`` around each row (s, a)."""
    _name = "sa-rect-l1"


class SRectL1(_Set):
    """One L1 budget ``radius`` per state."""
    _name = "s-rect-l1"


class SaRectLinf(_Set):
    """An L-infinity box around each row."""
    _name = "sa-rect-linf"


class SRectLinf(_Set):
    """One L-infinity budget per state."""
    _name = "s-rect-linf"


class SaRectL2(_Set):
    """An L2 ball around each row."""
    _name = "sa-rect-l2"


class SRectL2(_Set):
    """One L2 budget per state."""
    _name = "s-rect-l2"


class SaRectKl(_Set):
    """A KL ball around each row."""
    _name = "sa-rect-kl"


# Utilities -----------------------------------------------------------------------------------

class _Utility:
    kind = "linear"

    def table(self) -> Dict[str, Any]:
        t = {"kind": self.kind}
        t.update({k: _tolist(v) for k, v in vars(self).items() if v is not None})
        return t


class Linear(_Utility):
    """``<c, lam>``: plain and robust MDPs (default: the model's own costs or rewards)."""
    kind = "linear"

    def __init__(self, cost=None):
        self.cost = cost


class StateEntropy(_Utility):
    """Entropy of the state occupancy (pure exploration)."""
    kind = "state-entropy"


class StateActionEntropy(_Utility):
    """Entropy of the state-action occupancy."""
    kind = "state-action-entropy"


class KlImitation(_Utility):
    """KL divergence to the occupancy of ``expert_policy`` (S, A) under the nominal kernel."""
    kind = "kl-imitation"

    def __init__(self, expert_policy):
        self.expert_policy = expert_policy


class Distance(_Utility):
    """Squared distance to the occupancy of ``expert_policy``."""
    kind = "distance"

    def __init__(self, expert_policy):
        self.expert_policy = expert_policy


class Constrained(_Utility):
    """A linear cost with constraints ``[(cost_i, threshold_i), ...]`` as a log barrier or a
    quadratic penalty (``form``) of weight ``mu``."""
    kind = "constrained"

    def __init__(self, constraints, cost=None, form: str = "log-barrier", mu: float = 1.0):
        self.constraints = [{"cost": _tolist(c), "threshold": float(t)} for c, t in constraints]
        self.cost = cost
        self.form = form
        self.mu = mu


class EntropyRegularized(_Utility):
    """A linear cost plus ``mu`` times the negative policy entropy."""
    kind = "entropy-regularized"

    def __init__(self, cost=None, mu: float = 0.1):
        self.cost = cost
        self.mu = mu


class Sum(_Utility):
    """A weighted sum ``[(weight, utility), ...]`` of built-in utilities."""
    kind = "sum"

    def __init__(self, terms):
        self.terms = list(terms)

    def table(self) -> Dict[str, Any]:
        out = []
        for w, u in self.terms:
            t = u.table()
            t["weight"] = float(w)
            out.append(t)
        return {"kind": "sum", "terms": out}


# Policies ------------------------------------------------------------------------------------

class _Policy:
    name = "direct"

    def table(self) -> Dict[str, Any]:
        t = {"parameterization": self.name}
        t.update({k: _tolist(v) for k, v in vars(self).items() if v is not None})
        return t


class Direct(_Policy):
    """``theta = pi``; every offered action at least ``floor``."""
    name = "direct"

    def __init__(self, floor: float = 0.0):
        self.floor = floor


class Softmax(_Policy):
    """``pi(a|s) ~ exp theta(s, a)``, ``|theta| <= bound``."""
    name = "softmax"

    def __init__(self, bound: float = 10.0):
        self.bound = bound


class LogLinear(_Policy):
    """``pi(a|s) ~ exp <phi(s, a), theta>`` with features (S, A, d)."""
    name = "log-linear"

    def __init__(self, features, bound: float = 10.0):
        self.features = features
        self.bound = bound


# Solvers -------------------------------------------------------------------------------------

class _Solver:
    name = "ppi"

    def __init__(self, **settings):
        self.settings = settings

    def table(self) -> Dict[str, Any]:
        t = {"algorithm": self.name}
        t.update({k: _tolist(v) for k, v in self.settings.items()})
        return t


class PPI(_Solver):
    """Partial policy iteration (robust DP; keys: tolerance, max_iterations, ...)."""
    name = "ppi"


class RobustVI(_Solver):
    """Robust value iteration."""
    name = "robust-vi"


class RobustVIGS(_Solver):
    """Robust value iteration, Gauss-Seidel."""
    name = "robust-vi-gs"


class RobustMPI(_Solver):
    """Robust modified policy iteration."""
    name = "robust-mpi"


class Algorithm1(_Solver):
    """The paper's two-phase stochastic gradient descent-ascent (keys: k, t, alpha, beta, k2,
    t2, a, b, l_xixi, groups, mode, ...)."""
    name = "algorithm1"


class Algorithm2(_Solver):
    """The paper's global method for s-rectangular polyhedral sets (keys: k, beta, sigma,
    epsilon, inner_iterations, tolerance)."""
    name = "algorithm2"


class DoubleLoop(_Solver):
    """Projected gradient on the worst case (a local method)."""
    name = "double-loop"


# Results -------------------------------------------------------------------------------------

class Result:
    """What a solve, an evaluation or a certificate found.

    Attributes: ``status`` ("converged", "finished", "max-iterations", "stalled", "failed",
    "infeasible", ...), ``message``, ``algorithm``, ``objective``, ``objective_sense``,
    ``worst_case``, ``lower_bound`` and ``gap`` (when certified), ``policy`` (S, A),
    ``values`` (S,) or None, ``occupancy`` (S, A), ``iterations``, ``samples``, ``seconds``,
    ``seed``, ``history`` (per-iteration records as a dict of arrays).
    """

    def __init__(self, d: Dict[str, Any]):
        self._d = d
        for k in ("status", "message", "algorithm", "objective", "objective_sense",
                  "worst_case", "lower_bound", "gap", "policy", "values", "occupancy",
                  "iterations", "samples", "seconds", "seed"):
            setattr(self, k, d[k])
        self.history: Dict[str, np.ndarray] = d.get("history") or {}

    @property
    def kernel_sparse(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The worst kernel on its pattern: ``(row_ptr, next_states, probabilities)``; row
        ``s * A + a`` holds entries ``row_ptr[r]:row_ptr[r + 1]``."""
        return self._d["kernel_row_ptr"], self._d["kernel_cols"], self._d["kernel_values"]

    @property
    def kernel(self) -> np.ndarray:
        """The worst kernel as a dense array (S, A, S)."""
        ns, na = self._d["shape"]
        ptr, cols, vals = self.kernel_sparse
        out = np.zeros((ns * na, ns))
        rows = np.repeat(np.arange(ns * na), np.diff(ptr.astype(np.int64)))
        np.add.at(out, (rows, cols.astype(np.int64)), vals)
        return out.reshape(ns, na, ns)

    def to_json(self, dense_kernel: bool = False) -> str:
        """The result document ``rrl solve --out`` writes (docs/result-format.md)."""
        return self._d["handle"].to_json(dense_kernel)

    def history_frame(self):
        """The history as a pandas DataFrame (needs pandas)."""
        import pandas as pd  # noqa: PLC0415 (optional dependency)
        return pd.DataFrame(self.history)

    def __repr__(self) -> str:
        extra = f", gap={self.gap:.3e}" if self.gap is not None else ""
        return (f"Result({self.status}, {self.algorithm}, objective={self.objective:.9g}, "
                f"worst_case={self.worst_case:.9g}{extra})")


# Problems ------------------------------------------------------------------------------------

def _is_python_utility(u: Any) -> bool:
    return u is not None and not isinstance(u, _Utility) and hasattr(u, "value") and hasattr(u, "gradient")


class Problem:
    """A model with an ambiguity set, a utility, a policy class and a solver.

    ``utility`` is a built-in utility or any object with ``value(lam) -> float`` and
    ``gradient(lam) -> (S, A)`` (numpy (S, A) in; ``convex = True`` by default), which every
    general-utility algorithm then uses. ``occupancy`` is the convention the utility reads:
    ``"unnormalized"`` (mass 1/(1-gamma)) or ``"normalized"`` (mass 1).
    """

    def __init__(self, model: Optional[Model] = None, ambiguity: Optional[_Set] = None,
                 utility: Any = None, policy: Optional[_Policy] = None,
                 solver: Optional[_Solver] = None, occupancy: str = "unnormalized",
                 seed: Optional[int] = None, *, _native=None):
        if _native is not None:
            self._p = _native
            return
        if model is None:
            raise InputError("Problem: give a model (or use Problem.from_toml / from_dict)")
        spec: Dict[str, Any] = {}
        if ambiguity is not None:
            spec["ambiguity"] = ambiguity.table()
        py_utility = None
        if _is_python_utility(utility):
            py_utility = utility
            spec["utility"] = {"occupancy": occupancy}
            if solver is None:
                solver = Algorithm1()
        else:
            u = (utility or Linear()).table()
            u["occupancy"] = occupancy
            spec["utility"] = u
        if policy is not None:
            spec["policy"] = policy.table()
        s = solver.table() if solver is not None else {}
        if seed is not None:
            s["seed"] = int(seed)
        if s:
            spec["solver"] = s
        convex = bool(getattr(py_utility, "convex", True)) if py_utility is not None else True
        self._p = _rrl.Problem(json.dumps(spec), model._m, py_utility, convex)

    @classmethod
    def from_dict(cls, spec: Dict[str, Any], model: Optional[Model] = None) -> "Problem":
        """From the tables of a problem file as a dict (``{"mdp": {...}, "ambiguity": ...}``);
        ``model`` replaces ``mdp``."""
        return cls(_native=_rrl.Problem(json.dumps(_tolist_dict(spec)),
                                        model._m if model is not None else None))

    @classmethod
    def from_toml(cls, text_or_path: Union[str, os.PathLike]) -> "Problem":
        """From problem-file text, or a path to a problem file."""
        if isinstance(text_or_path, os.PathLike) or (
                isinstance(text_or_path, str) and "\n" not in text_or_path
                and os.path.exists(text_or_path)):
            return cls(_native=_rrl.Problem.load(os.fspath(text_or_path)))
        return cls(_native=_rrl.Problem.from_toml(text_or_path))

    def to_toml(self) -> str:
        """The problem as problem-file TOML."""
        return self._p.to_toml()

    @property
    def model(self) -> Model:
        """The model the problem runs on."""
        return Model(_native=self._p.model())

    def solve(self, seed: Optional[int] = None, certify: bool = False,
              callback: Optional[Callable[[Dict[str, float]], Any]] = None, every: int = 1,
              keep_history: bool = True, progress: bool = False) -> Result:
        """Runs the solver (GIL released; Ctrl-C stops it). ``callback(record)`` sees every
        ``every``-th iteration's record (a dict); ``progress=True`` shows a tqdm bar (when tqdm
        is installed). A solver that does not converge returns a result with its status; bad
        input raises :class:`InputError`."""
        bar = None
        if progress:
            try:
                from tqdm.auto import tqdm  # noqa: PLC0415 (optional dependency)
            except ImportError:
                tqdm = None
            if tqdm is not None:
                bar = tqdm(unit="it")
                user = callback

                def callback(record, _user=user):
                    bar.update(every)
                    bar.set_postfix(objective=f"{record['objective']:.6g}")
                    if _user is not None:
                        _user(record)
        try:
            return Result(self._p.solve(seed, certify, callback, int(every), keep_history))
        finally:
            if bar is not None:
                bar.close()

    def native_seconds(self, reps: int = 10) -> float:
        """Seconds per build and solve in Rust alone (the baseline of the call-overhead
        benchmark)."""
        return self._p.native_seconds(int(reps))

    def evaluate(self, policy) -> Result:
        """The worst case of ``policy`` (S, A) over the ambiguity set, its kernel and occupancy."""
        return Result(self._p.evaluate(np.asarray(policy, dtype=float), False))

    def certify(self, policy) -> Result:
        """:meth:`evaluate` with a lower bound on the robust optimum and the gap."""
        return Result(self._p.evaluate(np.asarray(policy, dtype=float), True))


def _tolist_dict(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _tolist_dict(v) for k, v in d.items()}
    return _tolist(d)


def sweep(sweep_file, out, **options):
    """Runs a sweep (a sweep file's path, or an :class:`rrl.sweeps.Sweep`) into the folder
    ``out``; options as :func:`rrl.sweeps.run` (``resume``, ``engine``, ``workers``,
    ``address``, ``quiet``). Returns the results table's rows."""
    from . import sweeps  # noqa: PLC0415
    s = sweep_file if isinstance(sweep_file, sweeps.Sweep) else sweeps.load(sweep_file)
    return sweeps.run(s, out, **options)


def reproduce(quick: bool = False, exact: bool = False, seed: int = 0,
              batch: Optional[int] = None, estimator: str = "score",
              budget: Optional[float] = None, ema: Optional[float] = None) -> Dict[str, Any]:
    """The paper's Appendix-A experiment (``rrl reproduce``): returns ``{"summary": ...,
    "log": [records]}``, the same numbers the command line writes. ``estimator`` is
    ``"score"`` (the paper's), ``"baseline"`` or ``"model-based"``; ``budget`` multiplies every
    batch size; ``ema`` is the moving-average weight of the sampled gradients (as
    ``rrl reproduce --estimator/--budget/--ema``)."""
    d = _rrl.reproduce(quick, exact, seed, batch, estimator, budget, ema)
    return {"summary": json.loads(d["summary_json"]), "log": [json.loads(r) for r in d["log"]]}
