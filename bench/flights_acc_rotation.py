"""What drives the hand-held flights' NEES of (D, b): the simulated accelerometer's error E, split into its
symmetric part (scale and non-orthogonality, which the filter learns as gravity turns in the body) and its
antisymmetric part (a rotation of the accelerometer against the body, which no sensor sees and only
``NoiseConfig.acc_matrix_std``'s prior covers).

Reads a results file of ``bench/ekf_flights.py`` (its per-flight NEES), draws the same flights again
(:func:`ekf_flights.draw_flight`, no filter run) and prints, per flight, |sym(E)|_F, |skew(E)|_F and the NEES,
then the correlation of each filter's NEES with each part, and the mean NEES of the flights below and above
the simulation's expected |skew(E)|_F (``acc_scale * sqrt(3)``: six entries of variance acc_scale^2 / 2)::

    python bench/flights_acc_rotation.py [--results bench/results/ekf_flights.txt] [--seed 0] [--minutes 10]
                                         [--acc-scale 0.005] [--motion acc_rms=1.1 --motion vel_tau=0.35]

The flights' settings must be those the results file was made with (its header says them).
"""
from __future__ import annotations

import argparse
import os
import re
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from ekf_flights import draw_flight  # noqa: E402

from estimator import NoiseConfig  # noqa: E402

ROW = re.compile(r"^(handheld|drone)\s+(\d+)\s.*?EKF:\s+\S+\s+\S+\s+\S+\s+\S+\s+(\S+)\s+0\s"
                 r"(?:.*?smoother:\s+\S+\s+\S+\s+\S+\s+\S+\s+(\S+)\s+0\s)?")


def read_nees(path):
    """{(kind, i): (EKF NEES, smoother NEES or nan)} of the flights that exited 0."""
    out = {}
    with open(path) as fh:
        for line in fh:
            m = ROW.match(line)
            if m:
                out[(m.group(1), int(m.group(2)))] = (float(m.group(3)), float(m.group(4) or "nan"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=os.path.join(HERE, "results", "ekf_flights.txt"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--acc-bias", type=float, default=0.05)
    ap.add_argument("--acc-scale", type=float, default=0.005)
    ap.add_argument("--motion", action="append", default=[], metavar="FIELD=VALUE")
    a = ap.parse_args(argv)
    motion = {k: float(v) for k, _, v in (m.partition("=") for m in a.motion)}
    nees = read_nees(a.results)
    if not nees:
        raise SystemExit(f"{a.results}: no flight rows")
    rows = []
    print(f"{'kind':8s} {'#':>3s} {'|sym E|':>8s} {'|skew E|':>8s} {'NEES EKF':>9s} {'smoother':>9s}")
    for (kind, i), (ne, ns) in sorted(nees.items()):
        _, log = draw_flight(kind, i, a.seed, a.minutes, a.acc_bias, a.acc_scale, motion, 0.0)
        E = log.meta["true_acc_matrix"] - np.eye(3)
        sym, skew = np.linalg.norm(0.5 * (E + E.T)), np.linalg.norm(0.5 * (E - E.T))
        rows.append((sym, skew, ne, ns))
        print(f"{kind:8s} {i:3d} {sym:8.4f} {skew:8.4f} {ne:9.1f} {ns:9.1f}")
    sym, skew, ne, ns = (np.array(c) for c in zip(*rows))
    expected = a.acc_scale * np.sqrt(3.0)
    prior = NoiseConfig().acc_matrix_std
    print(f"\nexpected |skew E| {expected:.4f} (the model's prior implies {prior * np.sqrt(3.0):.4f}: "
          f"acc_matrix_std {prior:g})")
    for name, v in (("EKF", ne), ("smoother", ns)):
        if np.all(np.isnan(v)):
            continue
        low = skew < expected
        print(f"{name}: NEES correlation with |skew E| {np.corrcoef(v, skew)[0, 1]:.2f}, with |sym E| "
              f"{np.corrcoef(v, sym)[0, 1]:.2f}; mean NEES of the {low.sum()} flights below the expected |skew E| "
              f"{v[low].mean():.1f}, of the {(~low).sum()} above {v[~low].mean():.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
