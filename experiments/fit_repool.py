"""Re-estimate saved fits with today's pooled estimate, from their averaged steps (no refitting).

    python experiments/fit_repool.py RESULTS.json [--write]

``RESULTS.json`` is a results file of experiments/fit_mitsuba_targets.py, fit_photos.py or
fit_recovery.py. Each row whose fit saved its averaged steps (experiments/.cache/*_steps.npz)
is pooled again by :func:`glasspt.inverse.errors.pool`: the loop's renders are the same, so the
estimate and its standard errors are what a fit with today's code gives, whenever only the
estimate from those renders has changed since. (The pooled estimate does not depend on the
point it starts from: the scores are linear in theta.) Prints each row's old and new ior and
largest Kt error and their largest |z|; ``--write`` replaces the rows' value, stderr, error and
z in the file (atomically) and records the date in ``repooled``.
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import numpy as np
from fit_pool_diagnostics import load_steps
from fit_recovery import STARTS

from glasspt.inverse import errors
from glasspt.inverse.bounds import ranges_for

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "experiments" / ".cache"


def steps_file(meta: dict, row: dict) -> Path:
    """Where the experiment that wrote ``row`` saved its fit's averaged steps."""
    s = STARTS.index(tuple(row["start"]))
    if "case" in row:  # fit_mitsuba_targets.py
        return CACHE / f"fit_mitsuba_{row['case']}_start{s}_seed{meta['seed']}_steps.npz"
    if "variant" in row:  # fit_photos.py
        return CACHE / f"fit_photos_{meta['scene']}_{row['variant']}_start{s}_seed{meta['seed']}_steps.npz"
    return CACHE / f"fit_recovery_{meta['scene']}_start{s}_steps.npz"


def fields_of(row: dict) -> list[str]:
    """Each entry's field name (``ior``, ``Kt``, ``gain``)."""
    names = row.get("names") or ["glass.ior", "glass.Kt[0]", "glass.Kt[1]", "glass.Kt[2]"]
    return [n.split(".", 1)[1].split("[")[0] for n in names]


def repool(meta: dict, row: dict) -> dict | None:
    """The row's value, stderr, error and z from its saved steps, or None where none were saved."""
    path = steps_file(meta, row)
    if not path.is_file():
        return None
    steps = load_steps(path)
    lo, hi = ranges_for(fields_of(row))
    pooled = errors.pool(steps, int(steps["count"][0].sum()), steps["theta"].mean(axis=0), lo, hi)
    se = np.sqrt(np.diag(pooled.covariance))
    value = pooled.value
    err = np.asarray(row["error"], np.float64)
    truth = np.asarray(row["value"], np.float64)[:err.size] - err
    new_err = value[:err.size] - truth
    return {"value": value.tolist(), "stderr": se.tolist(), "error": new_err.tolist(),
            "z": (new_err / se[:err.size]).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--write", action="store_true", help="replace the rows' estimates in RESULTS.json")
    args = ap.parse_args()
    meta = json.loads(args.results.read_text())
    print("| row | start | ior err, was | ior err | max Kt err, was | max Kt err | max abs z, was | max abs z |")
    print("|---|---|---|---|---|---|---|---|")
    changed = 0
    for row in meta["rows"]:
        new = repool(meta, row)
        if new is None:
            continue
        old_e, new_e = np.asarray(row["error"]), np.asarray(new["error"])
        label = row.get("case") or row.get("variant") or meta.get("scene")
        print(f"| {label} | {tuple(row['start'])} | {old_e[0]:+.4f} | {new_e[0]:+.4f} | "
              f"{np.max(np.abs(old_e[1:4])):.4f} | {np.max(np.abs(new_e[1:4])):.4f} | "
              f"{np.max(np.abs(row['z'])):.1f} | {np.max(np.abs(new['z'])):.1f} |")
        row.update(new, repooled=datetime.date.today().isoformat())
        changed += 1
    if args.write and changed:
        tmp = args.results.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(meta, indent=1))
        tmp.replace(args.results)
        print(f"{changed} rows rewritten in {args.results}")


if __name__ == "__main__":
    main()
