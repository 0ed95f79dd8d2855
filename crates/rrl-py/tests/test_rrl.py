"""The Python package against published values, the command line, gymnasium's own tables and
an independent numpy value iteration."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import rrl

ROOT = Path(__file__).resolve().parents[3]
EXAMPLES = ROOT / "examples"
RRL_BIN = Path(os.environ.get("RRL_BIN", ROOT / "target" / "debug" / "rrl"))


def cli_result(*args):
    """The result JSON the command line writes to stdout for `rrl ARGS -o -`."""
    out = subprocess.run([str(RRL_BIN), "--quiet", *args, "-o", "-"], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout)


def same_numbers(result, doc):
    """Every number a result shares with the CLI's document, bit for bit."""
    assert result.status == doc["status"]
    assert result.objective == doc["objective"]
    assert result.worst_case == doc["worst_case"]
    assert np.array_equal(result.policy, np.array(doc["policy"]))
    assert np.array_equal(result.occupancy, np.array(doc["occupancy"]))
    if doc.get("values") is not None:
        assert np.array_equal(result.values, np.array(doc["values"]))
    assert json.loads(result.to_json())["objective"] == doc["objective"]


def test_craam_chain_values_and_cli():
    # SPEC §10: CRAAM's chain, V* = (8.91, 9.9, 11.0) without ambiguity.
    problem = rrl.Problem.from_toml(str(EXAMPLES / "craam-chain.toml"))
    result = problem.solve()
    assert np.allclose(result.values, [8.91, 9.9, 11.0], atol=1e-9)
    same_numbers(result, cli_result("solve", str(EXAMPLES / "craam-chain.toml")))
    # The same model from Python: the file's rows through Model.from_craam.
    model = rrl.Model.from_craam(EXAMPLES / "data" / "chain.csv", gamma=0.9)
    again = rrl.Problem(model, ambiguity=rrl.SRectL1(0.0, support="nominal"),
                        solver=rrl.PPI(tolerance=1e-9)).solve()
    assert np.array_equal(again.values, result.values)


def test_two_state_robust_check():
    # The public two-state check: robust optimum 3.36 with values (3.36, 2.16).
    result = rrl.Problem.from_toml(str(EXAMPLES / "two-state.toml")).solve()
    assert abs(result.objective - 3.36) < 1e-9
    assert np.allclose(result.values, [3.36, 2.16], atol=1e-9)
    same_numbers(result, cli_result("solve", str(EXAMPLES / "two-state.toml")))
    cert = rrl.Problem.from_toml(str(EXAMPLES / "two-state.toml")).certify(result.policy)
    assert cert.lower_bound <= cert.worst_case + 1e-9 or cert.objective_sense == "reward"
    assert cert.gap is not None and cert.gap < 1e-7


def test_reproduce_matches_the_command_line(tmp_path):
    run = rrl.reproduce(quick=True)
    start = run["summary"]["initial"]
    # The preset's start point (SPEC §7): F = 13.864039054415821, total gradient mapping
    # 0.0896580749898897.
    assert start["objective"] == 13.864039054415821
    assert abs(start["grad_map_total"] - 0.0896580749898897) < 1e-15
    subprocess.run([str(RRL_BIN), "--quiet", "reproduce", "--quick", "--out", str(tmp_path)],
                   check=True)
    cli = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(cli) == len(run["log"])
    for a, b in zip(cli, run["log"]):
        a.pop("seconds"), b.pop("seconds")
        assert a == b


def test_reproduce_estimators_match_the_command_line(tmp_path):
    run = rrl.reproduce(quick=True, estimator="model-based", budget=2, ema=0.2, seed=5)
    s = run["summary"]["settings"]
    assert (s["estimator"], s["ema"], s["groups"][0]["m_lambda"]) == ("model-based", 0.2, 30)
    subprocess.run([str(RRL_BIN), "--quiet", "reproduce", "--quick", "--estimator", "model-based",
                    "--budget", "2", "--ema", "0.2", "--seed", "5", "--out", str(tmp_path)],
                   check=True)
    cli = json.loads((tmp_path / "summary.json").read_text())
    assert cli["final"] == run["summary"]["final"]
    with pytest.raises(ValueError, match="estimator"):
        rrl.reproduce(quick=True, estimator="magic")
    with pytest.raises(ValueError, match="budget"):
        rrl.reproduce(quick=True, budget=0)


def numpy_value_iteration(table, gamma, iters=5000):
    """V(s) = max_a sum p (r + gamma (1 - done) V(s')) from gymnasium's own P."""
    n = len(table)
    v = np.zeros(n)
    for _ in range(iters):
        q = np.array([[sum(p * (r + gamma * (0.0 if d else v[t])) for p, t, r, d in table[s][a])
                       for a in sorted(table[s])] for s in range(n)])
        new = q.max(axis=1)
        if np.max(np.abs(new - v)) < 1e-13:
            v = new
            break
        v = new
    return v


@pytest.mark.parametrize("env_id,kwargs", [
    ("FrozenLake-v1", {"map_name": "4x4", "is_slippery": True}),
    ("FrozenLake-v1", {"map_name": "4x4", "is_slippery": False}),
    ("FrozenLake-v1", {"map_name": "8x8", "is_slippery": True}),
    ("FrozenLake-v1", {"map_name": "8x8", "is_slippery": False}),
    ("Taxi-v4", {}),
    ("CliffWalking-v1", {}),
])
def test_from_gymnasium(env_id, kwargs):
    gym = pytest.importorskip("gymnasium")
    env = gym.make(env_id, **kwargs)
    table = env.unwrapped.P
    gamma = 0.95
    model = rrl.Model.from_gymnasium(env, gamma=gamma)
    n = len(table)
    P, R, _ = model.to_dense()
    ended = sorted({t for s in range(n) for outs in table[s].values()
                    for p, t, r, d in outs if d and p > 0})
    copy = {t: n + k for k, t in enumerate(ended)}
    assert model.n_states == n + len(ended)
    # Every (s, a) row and reward is the environment's (a done transition goes to the
    # absorbing copy of its next state).
    for s in range(n):
        for a, outcomes in table[s].items():
            row = np.zeros(model.n_states)
            reward = np.zeros(model.n_states)
            for p, t, r, d in outcomes:
                target = copy[t] if d else t
                row[target] += p
                reward[target] = r
            assert np.allclose(P[s, a], row, atol=1e-15), (s, a)
            assert np.array_equal(R[s, a][row > 0], reward[row > 0]), (s, a)
    for c in copy.values():
        assert np.all(P[c, :, c] == 1.0) and np.all(R[c, :, c] == 0.0)
    rho = model.initial
    assert np.allclose(rho[:n], env.unwrapped.initial_state_distrib)
    # Nominal values equal a plain value iteration on the table.
    result = rrl.Problem(model, solver=rrl.PPI(tolerance=1e-10)).solve()
    v = numpy_value_iteration(table, gamma)
    assert np.allclose(result.values[:n], v, atol=1e-8)


class PyStateEntropy:
    """The built-in state entropy, written in numpy."""
    convex = True

    def value(self, lam):
        d = lam.sum(axis=1)
        d = d[d > 0]
        return float(np.sum(d * np.log(d)))

    def gradient(self, lam):
        d = lam.sum(axis=1)
        g = np.log(np.maximum(d, 1e-300)) + 1.0
        return np.repeat(g[:, None], lam.shape[1], axis=1)


@pytest.mark.parametrize("solver", [
    rrl.Algorithm2(k=40),
    rrl.Algorithm1(mode="exact", k=5, k2=5),
    rrl.Algorithm1(k=3, k2=3),
    rrl.DoubleLoop(k=30),
])
def test_a_python_utility_equals_the_built_in_one(solver):
    model = rrl.domains.garnet(states=6, actions=3, branching=3, seed=11, gamma=0.9)
    common = dict(ambiguity=rrl.SRectL1(0.2, support="nominal"), occupancy="normalized",
                  solver=solver)
    built_in = rrl.Problem(model, utility=rrl.StateEntropy(), **common).solve(seed=3)
    python = rrl.Problem(model, utility=PyStateEntropy(), **common).solve(seed=3)
    assert python.status == built_in.status
    assert abs(python.worst_case - built_in.worst_case) <= 1e-10
    # numpy's log and Rust's differ in the last bit on some builds (numpy 1.26); over many
    # iterations the policies then part by ~1e-8 where the worst case is flat.
    assert np.max(np.abs(python.policy - built_in.policy)) <= 1e-6
    # Robust evaluation and a certificate (Frank-Wolfe for the Python one) accept it too.
    cert = rrl.Problem(model, utility=PyStateEntropy(), **common).certify(python.policy)
    assert cert.lower_bound <= cert.worst_case + 1e-9


@pytest.mark.parametrize("bad", ["raise", "nan", "shape"])
def test_a_broken_python_utility_is_a_clear_error(bad):
    class Broken(PyStateEntropy):
        def gradient(self, lam):
            if bad == "raise":
                raise ValueError("no gradient today")
            if bad == "nan":
                return np.full(lam.shape, np.nan)
            return np.zeros(3)

    model = rrl.domains.river_swim(gamma=0.9)
    problem = rrl.Problem(model, ambiguity=rrl.SRectL1(0.1), utility=Broken(),
                          occupancy="normalized", solver=rrl.Algorithm2(k=5))
    try:
        result = problem.solve()
    except (rrl.InputError, rrl.SolverError) as e:
        message = str(e)
    else:
        assert result.status == "failed"
        message = result.message
    words = {"raise": "no gradient today", "nan": "NaN", "shape": "expected"}[bad]
    assert words in message, message


def test_unaligned_and_strided_arrays_are_read_as_they_are():
    rng = np.random.default_rng(5)
    P = rng.random((4, 2, 4)) + 0.1
    P /= P.sum(axis=2, keepdims=True)
    c = rng.random((4, 2))
    buf = bytearray(P.nbytes + 1)
    unaligned = np.frombuffer(buf, dtype=np.float64, count=P.size, offset=1).reshape(P.shape)
    unaligned[...] = P
    assert not unaligned.flags.aligned
    strided = np.asfortranarray(c)
    a = rrl.Problem(rrl.Model(unaligned, cost=strided, gamma=0.9)).solve()
    b = rrl.Problem(rrl.Model(P, cost=c, gamma=0.9)).solve()
    assert np.array_equal(a.values, b.values)


def test_errors_are_input_errors_with_the_cli_message():
    with pytest.raises(rrl.InputError, match=r"\[mdp\] capacity"):
        rrl.Problem.from_toml('[mdp]\nsource = "garnet"\ncapacity = 3\ngamma = 0.9\n')
    with pytest.raises(rrl.InputError, match="not one of|expected"):
        rrl.Problem.from_dict({"mdp": {"source": "nowhere"}})
    with pytest.raises(rrl.InputError, match="shape"):
        rrl.Model(np.zeros((2, 2, 3)), cost=np.zeros((2, 2)), gamma=0.9)
    model = rrl.domains.river_swim(gamma=0.9)
    with pytest.raises(rrl.InputError, match="policy"):
        rrl.Problem(model).evaluate(np.ones((6, 3)))


def test_round_trip_history_callback_and_kernel():
    model = rrl.domains.river_swim(gamma=0.9)
    problem = rrl.Problem(model, ambiguity=rrl.SaRectL1(0.1), utility=rrl.StateEntropy(),
                          occupancy="normalized",
                          solver=rrl.Algorithm1(mode="exact", k=4, k2=4))
    seen = []
    result = problem.solve(callback=seen.append, every=2)
    assert seen and all("objective" in r for r in seen)
    assert len(result.history["objective"]) == len(seen)
    kernel = result.kernel
    assert kernel.shape == (6, 2, 6)
    assert np.allclose(kernel.sum(axis=2), 1.0)
    assert np.allclose(result.policy.sum(axis=1), 1.0)
    again = rrl.Problem.from_toml(problem.to_toml().replace(
        'source = "paper-appendix-a"', 'source = "river-swim"\ngamma = 0.9'))
    assert again.to_toml() == rrl.Problem.from_toml(again.to_toml()).to_toml()


@st.composite
def small_models(draw):
    ns = draw(st.integers(2, 5))
    na = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 10_000))
    rng = np.random.default_rng(seed)
    P = rng.random((ns, na, ns)) + 0.05
    P /= P.sum(axis=2, keepdims=True)
    c = rng.random((ns, na))
    return rrl.Model(P, cost=c, gamma=draw(st.sampled_from([0.5, 0.9]))), draw(
        st.sampled_from([0.05, 0.2, 0.5]))


@settings(max_examples=25, deadline=None)
@given(small_models())
def test_robust_values_bound_nominal_ones(case):
    model, radius = case
    nominal = rrl.Problem(model, solver=rrl.PPI(tolerance=1e-10)).solve()
    robust = rrl.Problem(model, ambiguity=rrl.SaRectL1(radius),
                         solver=rrl.PPI(tolerance=1e-10)).solve()
    # Costs: nature can only make things worse.
    assert np.all(robust.values >= nominal.values - 1e-8)
    for r in (nominal, robust):
        assert np.allclose(r.policy.sum(axis=1), 1.0) and np.all(r.policy >= 0)
    cert = rrl.Problem(model, ambiguity=rrl.SaRectL1(radius)).certify(robust.policy)
    assert cert.lower_bound <= cert.worst_case + 1e-8


def test_ctrl_c_ends_a_long_solve_within_a_second():
    script = textwrap.dedent("""
        import rrl, sys
        model = rrl.domains.garnet(states=300, actions=4, branching=10, seed=1, gamma=0.99)
        p = rrl.Problem(model, ambiguity=rrl.SRectL1(0.1, support="nominal"),
                        utility=rrl.StateEntropy(), occupancy="normalized",
                        solver=rrl.Algorithm1(k=100000))
        print("start", flush=True)
        try:
            p.solve(keep_history=False)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            sys.exit(7)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "start"
    time.sleep(1.0)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    code = proc.wait(timeout=10)
    took = time.monotonic() - sent
    assert code == 7, proc.stdout.read()
    assert took < 1.0, took


def test_full_support_on_a_large_sparse_model_warns_before_the_set_is_built():
    # The command line's note, as a UserWarning. Turned into an error here, it stops the run
    # before the 4e8-entry set is built.
    import warnings
    model = rrl.domains.garnet(states=10_000, actions=4, branching=10, seed=1, gamma=0.99)
    problem = rrl.Problem(model, ambiguity=rrl.SRectL1(0.1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(UserWarning, match=r"400,000,000 entries, 1000× the model's 400,000"):
            problem.evaluate(np.full((10_000, 4), 0.25))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nominal = rrl.SRectL1(0.1, support="nominal")
        rrl.Problem(model, ambiguity=nominal).evaluate(np.full((10_000, 4), 0.25))
