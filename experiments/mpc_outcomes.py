"""How the closed-loop box-rotation trials end: the yaw path of every trial, classified.

Reads the trial files of a ``bilevel validate`` output directory (``trials/*.npz``: the yaw
of every execution sample, ``yaw_deg``, and the settled final yaw, ``final_yaw_deg``) and
sorts every trial by its final error ``e`` (settled yaw minus goal) and by the largest yaw
it reached on the way, ``y_max``:

``success``                    ``|e| < 2`` and ``y_max <= goal + 2``
``success after overshoot``    ``|e| < 2`` after ``y_max > goal + 2``: the box was turned back
``overshoot``                  ``e >= 2``
``turned back too far``        ``e <= -2`` after ``y_max > goal - 2`` (within or past the goal)
``short``                      ``e <= -2`` and never within 2 degrees of the goal from below

The box turns back when the pusher pushes its face on the other side of the centre (or,
less often, a neighbouring face around a corner): the planner's model (the square's
geometry, any point of any face) allows both, and the controller uses them.

It also compares, at every replan whose predicted and measured yaw changes over the next
planner step (``mpc_predicted`` and ``mpc_measured``) are both larger than 0.5 degrees in the
same direction, the measured change with the predicted one: the ratio's quantiles, for
forward and for turn-back steps.

    python experiments/mpc_outcomes.py results/mpc_x5_margin [more dirs] [--json FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bilevel.io import write_json

#: success tolerance [deg], as bilevel validate's
TOLERANCE_DEG = 2.0
CLASSES = ("success", "success after overshoot", "overshoot", "turned back too far", "short")


def classify(final_error: float, yaw_max: float, goal: float,
             tolerance: float = TOLERANCE_DEG) -> str:
    """The class of one trial (module docstring)."""
    if abs(final_error) < tolerance:
        return "success after overshoot" if yaw_max > goal + tolerance else "success"
    if final_error >= tolerance:
        return "overshoot"
    return "turned back too far" if yaw_max > goal - tolerance else "short"


#: predicted and measured yaw changes [deg] both beyond this count as a pulse
PULSE_DEG = 0.5


def pulse_ratios(predicted: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measured over predicted yaw change of the forward and of the turn-back pulses;
    ``predicted`` and ``measured`` (trials, steps) yaws [deg], ``predicted[:, k]`` the
    replan's prediction at step ``k`` of ``measured[:, k + 1]``."""
    want = predicted[:, :-1] - measured[:, :-1]
    got = measured[:, 1:] - measured[:, :-1]
    forward = (want > PULSE_DEG) & (got > PULSE_DEG)
    back = (want < -PULSE_DEG) & (got < -PULSE_DEG)
    return got[forward] / want[forward], got[back] / want[back]


def outcomes(directory: Path, controller: str | None = None) -> dict[str, dict[str, int]]:
    """``{trial file stem: {class: count}}`` plus ``"all"``, for one validation directory
    (only ``controller``'s trial files, ``RUN__CONTROLLER__PAD.npz``, if given), and
    ``"pulses"``: the quantiles (10, 50, 90 %) and counts of :func:`pulse_ratios`."""
    files = sorted(path for path in (directory / "trials").glob("*.npz")
                   if controller is None or path.stem.split("__")[1:2] == [controller])
    if not files:
        raise SystemExit(f"{directory}: no trials/*.npz (a bilevel validate output directory?)")
    table: dict[str, dict[str, int]] = {}
    total = dict.fromkeys(CLASSES, 0)
    forward: list[np.ndarray] = []
    back: list[np.ndarray] = []
    for path in files:
        with np.load(path, allow_pickle=False) as data:
            goal = float(np.ravel(data["goal_deg"])[0])
            finals = np.asarray(data["final_yaw_deg"], dtype=float)
            yaw_max = np.asarray(data["yaw_deg"], dtype=float).max(axis=1)
            if "mpc_predicted" in data:
                yaw = 0  # the box-rotation state starts with the yaw [rad]
                f, b = pulse_ratios(np.degrees(data["mpc_predicted"][:, :, yaw]),
                                    np.degrees(data["mpc_measured"][:, :, yaw]))
                forward.append(f)
                back.append(b)
        counts = dict.fromkeys(CLASSES, 0)
        for final, top in zip(finals, yaw_max):
            counts[classify(final - goal, top, goal)] += 1
        table[path.stem] = counts
        for k, v in counts.items():
            total[k] += v
    table["all"] = total
    table["pulses"] = {}
    for name, parts in (("forward", forward), ("turn-back", back)):
        ratios = np.concatenate(parts) if parts else np.zeros(0)
        q = [float(v) for v in np.percentile(ratios, [10, 50, 90])] if ratios.size else \
            [None] * 3  # JSON has no NaN
        table["pulses"][name] = {"count": int(ratios.size), "q10": q[0], "median": q[1],
                                 "q90": q[2]}
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="bilevel validate output directories")
    parser.add_argument("--json", type=Path, help="also write the counts as JSON")
    parser.add_argument("--controller", default=None,
                        help="only this controller's trials (e.g. mpc; default all)")
    args = parser.parse_args(argv)
    result = {str(d): outcomes(d, args.controller) for d in args.dirs}
    width = max(len(k) for t in result.values() for k in t)
    for directory, table in result.items():
        print(directory)
        print(" " * (width + 2) + "  ".join(f"{c:>24}" for c in CLASSES))
        for key, counts in table.items():
            if key != "pulses":
                print(f"  {key:<{width}}" + "  ".join(f"{counts[c]:>24}" for c in CLASSES))
        for name, q in table["pulses"].items():
            if not q["count"]:
                continue
            print(f"  {name} pulses: {q['count']}, measured / predicted yaw change "
                  f"{q['q10']:.2f} / {q['median']:.2f} / {q['q90']:.2f} (10 / 50 / 90 %)")
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
