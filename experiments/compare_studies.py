"""Compare two study output directories (``bilevel run --out DIR``) number for number.

    python experiments/compare_studies.py REFERENCE_DIR NEW_DIR [TOLERANCE]

Compares every summary row of ``summary.json`` (full precision; ``wall_time_s`` excepted),
every array of ``runs/<id>.npz`` (``meta`` excepted) to ``TOLERANCE`` (default 1e-9,
relative for the summary floats, absolute for the arrays), the solve and iteration counts
exactly, and the rows of ``summary.csv`` as text. Exits 1 if anything differs.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np


def _rows(directory: Path) -> dict[str, dict]:
    return {r["id"]: r for r in json.loads((directory / "summary.json").read_text())["runs"]}


def _csv(directory: Path) -> list[dict]:
    with open(directory / "summary.csv") as fh:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(fh)]


def compare(reference: Path, new: Path, tol: float) -> list[str]:
    """The differences found (empty when the studies agree)."""
    ref_rows, new_rows = _rows(reference), _rows(new)
    if ref_rows.keys() != new_rows.keys():
        return [f"runs differ: {sorted(ref_rows)} against {sorted(new_rows)}"]
    diffs = []
    for rid, ref in ref_rows.items():
        for key, value in ref.items():
            other = new_rows[rid].get(key)
            if key == "wall_time_s":
                continue
            if isinstance(value, float) and isinstance(other, float):
                if not abs(value - other) <= tol * max(1.0, abs(value)):
                    diffs.append(f"{rid}.{key}: {value!r} against {other!r}")
            elif value != other:
                diffs.append(f"{rid}.{key}: {value!r} against {other!r}")
        a = np.load(reference / "runs" / f"{rid}.npz")
        b = np.load(new / "runs" / f"{rid}.npz")
        for name in a.files:
            if name == "meta":
                continue
            if name not in b.files or a[name].shape != b[name].shape:
                diffs.append(f"{rid}.npz:{name}: missing or of another shape")
            elif not np.allclose(a[name], b[name], rtol=0.0, atol=tol):
                diffs.append(f"{rid}.npz:{name}: max difference "
                             f"{np.max(np.abs(a[name] - b[name])):.3g}")
    if _csv(reference) != _csv(new):
        diffs.append("summary.csv rows differ (wall_time_s excepted)")
    return diffs


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        print(__doc__)
        return 2
    tol = float(argv[2]) if len(argv) == 3 else 1e-9
    diffs = compare(Path(argv[0]), Path(argv[1]), tol)
    for line in diffs:
        print(line)
    print(f"{'DIFFERENT' if diffs else 'identical'} (tolerance {tol:g})")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
