"""Monte Carlo harness: random gyro errors, a simulated calibration session, every batch calibrator.

One *sample* draws a true calibration ``D = I + sD * N(0, 1)`` (per entry, unitless) and
``b = sb * N(0, 1)`` (per axis, rad/s), simulates a :class:`Scenario`'s protocol with
:func:`sim.paper_protocol` (or :func:`sim.handheld_protocol`) and :func:`sim.simulate_imu`, segments it with
the *true* segmentation (:func:`initcal.segmentation.from_truth`, so the detector's choices do not enter), and
calibrates it with each requested method:

* ``"cp-paper"``: cross-product, the paper's plain form (single-sample end points, no bias equations, OLS);
* ``"cp-rest"``: cross-product with rest windows as end points, rest bias equations and weights (default);
* ``"fong-paper"`` / ``"fong-rest"``: Fong's method with the same two choices.

Each result is the paper's eq. 9 and 10 (:meth:`initcal.GyroCalibration.errors`, relative, unitless) or a
*refusal* (:class:`initcal.UnobservableError`): refusals are counted and their first message kept, never
mixed with the numbers.

Random numbers: sample ``i`` of a run with seed ``s`` uses ``numpy.random.default_rng([s, i])`` for its truth
and its sensor noise, whatever the scenario, the worker count or the order of execution; so the levels of a
sweep share their random draws (common random numbers) and a run is reproducible to the bit.

Units: gyro noise in rad/s per sample (at the protocol's rate, 100 Hz by default), accelerometer noise in mg
per sample (1 mg = 9.80665e-3 m/s^2), sD unitless, sb rad/s.
"""
from __future__ import annotations

import multiprocessing
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from initcal import crossproduct, fong
from initcal.errors import UnobservableError
from initcal.model import GyroCalibration
from initcal.segmentation import from_truth
from initcal.units import G

from .protocol import handheld_protocol, paper_protocol
from .sensors import AccelModel, GyroModel, simulate_imu

#: method name -> (solver module, config factory)
METHODS = {
    "cp-paper": (crossproduct, crossproduct.CrossProductConfig.paper),
    "cp-rest": (crossproduct, crossproduct.CrossProductConfig),
    "fong-paper": (fong, crossproduct.CrossProductConfig.paper),
    "fong-rest": (fong, crossproduct.CrossProductConfig),
}
CP_METHODS = ("cp-paper", "cp-rest")
FONG_METHODS = ("fong-paper", "fong-rest")
ALL_METHODS = CP_METHODS + FONG_METHODS


@dataclass(frozen=True)
class Scenario:
    """One point of an experiment.

    n_rotations: 24 or 36; angle_deg: rotation angle, degrees; duration: s per rotation; profile: "smooth"
    or "constant"; gyro_noise: white noise, rad/s per sample; acc_noise_mg: accelerometer white noise, mg
    per sample; matrix_error: sD, the standard deviation of each entry of D - I (unitless); bias_error: sb,
    of each entry of b (rad/s); handheld_wobble_deg: 0 for the paper's fixed-axis protocol, otherwise the
    wobble of :func:`sim.handheld_protocol` (degrees per axis; its random shape comes from the sample's seed).
    """

    n_rotations: int = 24
    angle_deg: float = 90.0
    duration: float = 2.0
    profile: str = "smooth"
    gyro_noise: float = 5e-3
    acc_noise_mg: float = 5.0
    matrix_error: float = 0.05
    bias_error: float = 0.05
    handheld_wobble_deg: float = 0.0

    def with_(self, **kw):
        return replace(self, **kw)

    def trajectory(self, rng=None):
        """The ground-truth session (NED, body->NED quaternions, rad/s)."""
        kw = dict(n_rotations=self.n_rotations, angle_deg=self.angle_deg, duration=self.duration,
                  profile=self.profile)
        if self.handheld_wobble_deg > 0:
            return handheld_protocol(wobble_deg=self.handheld_wobble_deg, rng=rng, **kw)
        return paper_protocol(**kw)


#: The operating point of the paper's reproduction (method.md section 7).
BASE = Scenario()


def draw_truth(scenario: Scenario, rng):
    """A random true calibration: D = I + sD N(0,1) per entry, b = sb N(0,1) rad/s per axis."""
    D = np.eye(3) + scenario.matrix_error * rng.standard_normal((3, 3))
    b = scenario.bias_error * rng.standard_normal(3)
    return GyroCalibration(D, b, method="truth")


def simulate_sample(scenario: Scenario, index: int, seed: int = 0):
    """(truth, log, segmentation) of sample ``index``: the simulated session and its true segmentation."""
    rng = np.random.default_rng([seed, index])
    truth = draw_truth(scenario, rng)
    traj = _trajectory(scenario, rng)
    log = simulate_imu(traj, GyroModel(truth, noise_std=scenario.gyro_noise),
                       AccelModel(noise_std=scenario.acc_noise_mg * 1e-3 * G), rng=rng)
    seg = from_truth(traj.segments, log=log)
    return truth, log, seg


_TRAJ_CACHE: dict = {}


def _trajectory(scenario, rng):
    # the fixed-axis protocol is deterministic: build it once per process
    if scenario.handheld_wobble_deg > 0:
        return scenario.trajectory(rng)
    key = (scenario.n_rotations, scenario.angle_deg, scenario.duration, scenario.profile)
    if key not in _TRAJ_CACHE:
        _TRAJ_CACHE[key] = scenario.trajectory()
    return _TRAJ_CACHE[key]


def run_sample(scenario: Scenario, index: int, seed: int = 0, methods=ALL_METHODS):
    """Calibrate sample ``index`` with each method.

    Returns ``{method: {"e_D": float, "e_b": float, "seconds": float}}`` for an answer, or
    ``{method: {"refused": message, "seconds": float}}`` for an :class:`UnobservableError`.
    """
    truth, log, seg = simulate_sample(scenario, index, seed)
    out = {}
    for name in methods:
        solver, config = METHODS[name]
        t0 = time.perf_counter()
        try:
            cal = solver.calibrate(log, config(), seg)
        except UnobservableError as exc:
            out[name] = {"refused": str(exc), "seconds": time.perf_counter() - t0}
            continue
        out[name] = {**cal.errors(truth), "seconds": time.perf_counter() - t0}
    return out


def _task(args):
    scenario, index, seed, methods = args
    return index, run_sample(scenario, index, seed, methods)


@dataclass
class MethodResult:
    """What one method did over the samples it was given.

    e_D, e_b: the answers' errors (relative, unitless; refused samples are not in them); refused: number of
    refusals; refusal: the first refusal's message; samples: samples attempted; seconds: mean solve time, s.
    """

    samples: int = 0
    e_D: np.ndarray = field(default_factory=lambda: np.zeros(0))
    e_b: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refused: int = 0
    refusal: str = ""
    seconds: float = float("nan")

    @property
    def answered(self):
        return len(self.e_D)

    def summary(self):
        """Mean, median and 95th percentile of e_D and e_b in percent (NaN when every sample was refused)."""
        def stats(x):
            if len(x) == 0:
                return {"mean": float("nan"), "median": float("nan"), "p95": float("nan")}
            return {"mean": 100 * float(np.mean(x)), "median": 100 * float(np.median(x)),
                    "p95": 100 * float(np.percentile(x, 95))}
        return {"samples": self.samples, "answered": self.answered, "refused": self.refused,
                "e_D_pct": stats(self.e_D), "e_b_pct": stats(self.e_b), "seconds": self.seconds}


@dataclass
class MonteCarloResult:
    """Results of :func:`run` for one scenario: ``methods`` maps a method name to its :class:`MethodResult`."""

    scenario: Scenario
    seed: int
    methods: dict[str, MethodResult]
    wall_seconds: float

    def to_dict(self):
        return {"scenario": asdict(self.scenario), "seed": self.seed, "wall_seconds": self.wall_seconds,
                "methods": {k: {**v.summary(), "refusal": v.refusal} for k, v in self.methods.items()}}


def run(scenario: Scenario = BASE, samples: int = 100, methods=ALL_METHODS, fong_samples: int | None = None,
        seed: int = 0, workers: int = 1, pool=None) -> MonteCarloResult:
    """Monte Carlo of ``samples`` random error samples of ``scenario``.

    Fong's method (about 1 s per solve) runs on the first ``min(samples, fong_samples)`` samples only (all of
    them when ``fong_samples`` is None); the cross-product methods on all.  ``workers > 1`` spreads the samples
    over a :mod:`multiprocessing` pool (or pass an open ``pool``); the result does not depend on it.
    """
    t0 = time.perf_counter()
    n_fong = samples if fong_samples is None else min(samples, fong_samples)
    tasks = []
    for i in range(samples):
        ms = tuple(m for m in methods if m not in FONG_METHODS or i < n_fong)
        if ms:
            tasks.append((scenario, i, seed, ms))
    # the Fong samples first, so the slow tasks do not end up alone at the end of the pool
    if pool is not None:
        outs = list(pool.imap_unordered(_task, tasks, chunksize=1))
    elif workers > 1:
        with multiprocessing.get_context("fork").Pool(workers) as p:
            outs = list(p.imap_unordered(_task, tasks, chunksize=1))
    else:
        outs = [_task(t) for t in tasks]
    outs.sort(key=lambda o: o[0])
    results = {}
    for name in methods:
        rows = [o[1][name] for o in outs if name in o[1]]
        ok = [r for r in rows if "refused" not in r]
        ref = [r for r in rows if "refused" in r]
        results[name] = MethodResult(
            samples=len(rows),
            e_D=np.array([r["e_D"] for r in ok]),
            e_b=np.array([r["e_b"] for r in ok]),
            refused=len(ref),
            refusal=ref[0]["refused"] if ref else "",
            seconds=float(np.mean([r["seconds"] for r in rows])) if rows else float("nan"),
        )
    return MonteCarloResult(scenario, seed, results, time.perf_counter() - t0)
