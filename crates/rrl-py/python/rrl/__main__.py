"""``python -m rrl``: sweeps and studies (the Rust ``rrl`` binary solves single problems).

    python -m rrl sweep SWEEP.toml --out DIR [--resume] [--workers N] [--address ADDR]
                                   [--engine auto|ray|local] [--quiet]
    python -m rrl study robustness PROBLEM.toml --radii 0.05,0.1 [--perturbations N]
                                   [--distances ...] [--seed S] --out DIR

Exit codes: 0 every cell finished (converged or finished), 1 some cell did not, 2 bad input.
"""

import argparse
import sys


def _floats(text):
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    import rrl  # noqa: PLC0415
    from rrl import study, sweeps as sweep  # noqa: PLC0415

    ap = argparse.ArgumentParser(prog="python -m rrl", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    sw = sub.add_parser("sweep", help="run a sweep file's grid of problems")
    sw.add_argument("sweep")
    sw.add_argument("--out", required=True)
    sw.add_argument("--resume", action="store_true", help="skip the cells already finished")
    sw.add_argument("--workers", type=int, default=None, help="parallel tasks (default: cores)")
    sw.add_argument("--address", default=None, help="an existing Ray cluster's address")
    sw.add_argument("--engine", choices=["auto", "ray", "local"], default="auto")
    sw.add_argument("--quiet", action="store_true")
    st = sub.add_parser("study", help="studies of solved policies")
    st_sub = st.add_subparsers(dest="study", required=True)
    rb = st_sub.add_parser("robustness", help="returns of nominal and robust policies under "
                           "their worst kernels and random perturbations")
    rb.add_argument("problem")
    rb.add_argument("--radii", type=_floats, required=True)
    rb.add_argument("--perturbations", type=int, default=100)
    rb.add_argument("--distances", type=_floats, default=None)
    rb.add_argument("--seed", type=int, default=0)
    rb.add_argument("--out", required=True)
    rb.add_argument("--workers", type=int, default=None)
    rb.add_argument("--engine", choices=["auto", "ray", "local", "inline"], default="auto")
    args = ap.parse_args(argv)
    try:
        if args.command == "sweep":
            rows = sweep.run(sweep.load(args.sweep), args.out, resume=args.resume,
                             engine=args.engine, workers=args.workers, address=args.address,
                             quiet=args.quiet)
            bad = [r for r in rows if r["status"] not in ("converged", "finished")]
            if not args.quiet:
                print(f"{len(rows)} cells, {len(rows) - len(bad)} finished; table in {args.out}")
            return 1 if bad else 0
        report = study.robustness(args.problem, args.radii, args.perturbations, args.distances,
                                  args.seed, args.out, engine=args.engine, workers=args.workers)
        for name, vals in zip(report["policies"], report["worst_case"]["values"]):
            print(f"  {name:<14} worst case at radii {report['worst_case']['radii']}: "
                  + ", ".join(f"{v:.6g}" for v in vals))
        print(f"wrote {args.out}/summary.json, perturbations.csv, worst_case.csv, figures")
        return 0
    except (rrl.InputError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
