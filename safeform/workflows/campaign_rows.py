"""Fly or trace rows of a sweep (default: the campaign, scenarios/sweeps/campaign.yaml), to see why one did not settle.

    python -m safeform.workflows.campaign_rows 16 --trace 50                 # fly row 16, log the leader every 50 steps
    python -m safeform.workflows.campaign_rows 1 3 16 --fly --csv out.csv    # fly rows as the sweep does (run_one)
    python -m safeform.workflows.campaign_rows --sample qp,qp-distributed:40 --fly   # the first 40 such rows of the plan

A row's index is its position in the sweep's plan (``index`` in results.csv); the
scenario is the one the sweep's worker builds (``safeform.workflows.sweep.build_scenario``;
``safeform sweep SWEEP --scenario INDEX -o FILE`` writes it for ``safeform plan``).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time

import numpy as np

from safeform.workflows.sweep import build_scenario, load_sweep, run_one

COLUMNS = ("index", "filter", "kind", "agents", "obstacles", "tau", "assembly_time", "arrival_time", "settled_time",
           "stopping_bound", "settled_over_bound", "audit_passed", "hard_violations", "uncertified_steps",
           "sim_wall_time")


def _sample(runs, spec: str) -> list[int]:
    """``filters:count``: the first ``count`` runs of the plan flying one of ``filters``."""
    kinds, count = spec.split(":")
    chosen = set(kinds.split(","))
    return [r.index for r in runs if r.params.get("filter") in chosen][: int(count)]


def _trace(run, every: int) -> None:
    """Fly one run and print the leader's state, target and command every ``every`` steps."""
    from planners import make_planner
    from safeform.sim.loop import simulate

    sc = build_scenario(run)
    planner = make_planner(sc)
    inner = planner.step
    L = sc.leader
    goal = np.asarray(sc.goal, float)

    def step(obs):
        v = inner(obs)
        if obs.k % every == 0:
            tgt = getattr(planner, "target", goal)
            parts = ""
            if getattr(planner, "aware", False):
                from planners import consensus

                fb = consensus.leader_feedback(obs.p_delayed, sc.offsets, sc.adjacency, L)
                att = planner._leader_attraction(obs.p[L])
                rep = planner._repulsion(obs.p, planner.target + sc.offsets)[L]
                parts = f" fb={np.round(fb, 2)} att={np.round(att, 2)} rep={np.round(rep, 2)}"
            print(f"t={obs.t:6.2f} p0={np.round(obs.p[L], 2)} |g-p0|={np.linalg.norm(goal - obs.p[L]):6.2f} "
                  f"v0={np.round(obs.v[L], 2)} cmd0={np.round(v[L], 2)} target={np.round(tgt, 2)} "
                  f"max|e|={np.abs(obs.p - obs.p[L] - (sc.offsets - sc.offsets[L])).max():.2f}" + parts)
        return v

    planner.step = step  # type: ignore[method-assign]
    t0 = time.process_time()
    res = simulate(sc, planner=planner)
    print(f"arrival {res.arrival_time} settled {res.settled_time} t_max {sc.simulation.t_max:.2f} "
          f"uncertified {res.uncertified_steps} cpu {time.process_time() - t0:.1f} s; "
          f"subgoals {[(round(t, 2), np.round(p, 2).tolist()) for t, p in getattr(planner, 'subgoals', [])]}")


def main(argv: list[str] | None = None) -> int:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", nargs="*", type=int, help="plan indices")
    ap.add_argument("--sweep", default="scenarios/sweeps/campaign.yaml")
    ap.add_argument("--sample", help="filters:count, e.g. qp,qp-distributed:40")
    ap.add_argument("--fly", action="store_true", help="fly each row as the sweep does and print its row")
    ap.add_argument("--csv", help="with --fly: also write the rows to this CSV file")
    ap.add_argument("--trace", type=int, metavar="EVERY", help="fly each row and log the leader every EVERY steps")
    args = ap.parse_args(argv)
    sweep = load_sweep(args.sweep)
    rows = list(args.rows) + (_sample(sweep.runs, args.sample) if args.sample else [])
    runs = {r.index: r for r in sweep.runs}
    out_rows = []
    for i in rows:
        run = runs[i]
        if args.trace:
            print(f"# row {i}: {run.params}")
            _trace(run, args.trace)
        if args.fly:
            row = run_one(run)
            out_rows.append(row)
            print(" ".join(f"{k}={row.get(k)}" for k in COLUMNS) + (f" error={row['error']}" if row["error"] else ""),
                  flush=True)
    if args.csv and out_rows:
        import io

        from safeform.sim.trajectory import atomic_write_text

        keys = list(dict.fromkeys(k for r in out_rows for k in r))
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
        w.writeheader()
        w.writerows(out_rows)
        atomic_write_text(args.csv, buf.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(main())
