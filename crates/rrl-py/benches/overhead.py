"""The cost of calling rrl from Python against the same build and solve in Rust alone
(Problem.native_seconds), on Garnet models of 10 x 5 and 1000 x 10 (robust DP, s-rect L1).

Run: .venv/bin/python crates/rrl-py/benches/overhead.py
"""
import time

import rrl


def main():
    for states, actions, reps in [(10, 5, 200), (1000, 10, 5)]:
        model = rrl.domains.garnet(states=states, actions=actions, branching=min(states, 10),
                                   seed=1, gamma=0.99)
        problem = rrl.Problem(model, ambiguity=rrl.SRectL1(0.1, support="nominal"),
                              solver=rrl.PPI())
        problem.solve(keep_history=False)  # warm up
        native = problem.native_seconds(reps)
        t = time.perf_counter()
        for _ in range(reps):
            problem.solve(keep_history=False)
        python = (time.perf_counter() - t) / reps
        print(f"garnet {states}x{actions}: Python call {python * 1e3:.3f} ms, Rust alone "
              f"{native * 1e3:.3f} ms, overhead {(python - native) * 1e3:.3f} ms "
              f"({python / native:.2f}x)")


if __name__ == "__main__":
    main()
