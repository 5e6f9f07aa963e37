"""Gradient worst-case search against random search at equal simulation budget, in one invocation.

For each metric (max_error, rms_error) and each seed, the same compiled batch objective
(smojax/study/falsify.py) runs the [worst] gradient search and then a random search of the same
budget; a gradient evaluation is charged as many forward simulations as its measured time is worth.
Also the random search at 5× the budget, to say whether the gradient finds the same case at ≤ 1/5.

    .venv/bin/python benchmarks/worst_search.py experiments/worst/ex61_worst.toml --seeds 5 \
        --set solver.t_final=2.5 --set metrics.t_eval=1.5 --set metrics.t_end=2.5 --set fault.t0=0.5
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from smojax.config import load  # noqa: E402
from smojax.study.falsify import SEARCHES, Problem, random_search  # noqa: E402
from smojax.study.worst import prepare  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--metrics", nargs="+", default=["max_error", "rms_error"])
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", default=None)
    ap.add_argument("--random-multiple", type=int, default=5, help="also a random search of this many budgets (0: none)")
    args = ap.parse_args(argv)
    out = []
    for metric in args.metrics:
        cfg = load(args.config, args.set + [f"worst.metric={metric}"])
        exp, spec = prepare(cfg)
        t0 = time.perf_counter()
        prob = Problem(exp, spec)
        prob.compile(gradient=spec.method == "gradient")
        print(f"{metric}: compiled in {time.perf_counter() - t0:.1f} s; budget {spec.budget}, starts {spec.starts}, "
              f"restarts {spec.restarts}, method {spec.method}", file=sys.stderr)
        for seed in range(1, args.seeds + 1):
            prob.spec = dataclasses.replace(spec, seed=seed)
            g = SEARCHES[spec.method](prob)
            r = random_search(prob)
            r5 = random_search(prob, args.random_multiple * spec.budget) if args.random_multiple else None
            row = dict(metric=metric, seed=seed, gradient=g.best()["objective"], gradient_simulations=g.simulations,
                       gradient_cost=g.gradient_cost, random=r.best()["objective"], random_simulations=r.simulations,
                       random_5x=r5.best()["objective"] if r5 else float("nan"), gradient_seconds=g.seconds, random_seconds=r.seconds)
            out.append(row)
            print(json.dumps(row), file=sys.stderr)
    print("| metric | seed | gradient worst | simulations (gradient) | cost of a gradient [forward sims] | "
          "random worst (same budget) | random worst (5× budget) |")
    print("|---|---|---|---|---|---|---|")
    for r in out:
        print(f"| {r['metric']} | {r['seed']} | {r['gradient']:.5g} | {r['gradient_simulations']:.0f} | "
              f"{r['gradient_cost'] or float('nan'):.2f} | {r['random']:.5g} | {r['random_5x']:.5g} |")
    for metric in args.metrics:
        rs = [r for r in out if r["metric"] == metric]
        print(f"\n{metric}: median gradient {np.median([r['gradient'] for r in rs]):.5g}, median random "
              f"{np.median([r['random'] for r in rs]):.5g}, median random 5× {np.median([r['random_5x'] for r in rs]):.5g}; "
              f"gradient worse than random in {sum(r['gradient'] > r['random'] for r in rs)}/{len(rs)} seeds")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
