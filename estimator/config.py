"""Every tuning knob of the estimator, with its unit: :class:`NoiseConfig` (the model's noise, shared by the EKF
and the batch smoother) and :class:`EKFOptions` (the filter's mechanics), plus the broad prior on the gyro
calibration (:func:`factory_prior`) and the noise a log shows at rest (:func:`noise_from_rest`).

One set of defaults: ``GyroCalEKF()``, ``gyrocal refine LOG`` and every ``bench/`` script use these; a motion
class that needs other values has a named preset (:meth:`NoiseConfig.handheld`, :meth:`NoiseConfig.vehicle`,
:meth:`NoiseConfig.bench`; ``gyrocal refine --profile``).  The default *is* ``handheld()``.

Continuous-time white noise is given by the square root of its spectral density ("density"): a gyro white
noise of ``gyro_noise`` per sqrt(Hz) has a per-sample standard deviation ``gyro_noise * sqrt(rate)``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np


@dataclass
class NoiseConfig:
    """Process and measurement noise of the attitude + velocity + gyro-calibration model (:mod:`estimator.core`).

    gyro_noise: gyro white noise density, gyro output unit/sqrt(Hz) (rad/s/sqrt(Hz) for a rad/s gyro);
    matrix_rw: random-walk density of each entry of D, D's unit (output unit per rad/s)/sqrt(s) (0: D constant;
        the presets' values are for a rad/s gyro, where it is a share of the scale: see :meth:`for_gyro_scale`);
    bias_rw: random-walk density of b, output unit/sqrt(s) (the presets' values are for a rad/s gyro: see
        :meth:`for_gyro_scale`).  A MEMS gyro's bias moves in motion by more than its bias instability says
        (g-sensitivity, temperature, rectified vibration): against BROAD's optical truth the gyro's mean error
        over 10-s windows moves by ~1 mrad/s between the initial rest and the motion within a minute (trial 27:
        z -4.4 at rest, -5.0 to -5.8 mrad/s in motion; x 8.4 -> up to 9.4), i.e. ~1e-4 rad/s/sqrt(s) (VQF's
        defaults let its bias uncertainty grow from 0 to 0.1 deg/s in 100 s, ``biasForgettingTime``: 1.7e-4
        rad/s/sqrt(s) as a random walk).  1e-4 was chosen on BROAD's five tuning trials (02, 07, 16,
        25, 32) among 2e-5, 5e-5, 1e-4, 2e-4 and 4e-4 (mean total RMSE, EKF / smoother: 1.50 / 1.22, 1.34 / 1.09,
        1.22 / 1.05, 1.16 / 1.08, 1.16 / 1.16 deg; the bias that followed the motion took trial 16's heading
        from 1.07 to 0.45 deg); with 2e-5 a drifting bias went into D on logs with little rotation (a 5 % prior
        on BROAD's own gyro: trial 27's D_zz +3.5 % with a 1-sigma of 1.0 %; with 1e-4, +1.5 % of 1.8 %);
    acc_noise: accelerometer white noise, std per sample, m/s^2;
    acc_bias: accelerometer error that the bias state does not hold (scale error, misalignment, vibration
        rectification), m/s^2 (a per-interval error of the velocity increment; it keeps a rest from claiming a
        tilt better than the accelerometer's calibration);
    acc_offset_std: 1-sigma of the accelerometer's bias at the start, m/s^2 per body axis (the bias is a state,
        learnt as the sensor turns; ``acc_bias`` still covers the rest): 0.05 (5 mg, a factory-trimmed part
        after soldering, or one calibrated by ``gyrocal calibrate``'s accelerometer section) was chosen on
        BROAD's tuning trials among 0.03, 0.05 and 0.1 (0.1 let fast translation move it, trial 16 +1.5 deg);
        in simulation it holds a true bias of 0.1 m/s^2 per axis (D NEES as for none); acc_offset_rw: its
        random-walk density, m/s^2/sqrt(s);
    acc_offset_hold: the accelerometer's bias is held (not updated by the accelerometer) while the velocity
        prior's motion scale (``motion_tau``) is above this, unitless (0: never held).  A hand that swings the
        sensor turns it about a joint some decimetres away, and the centripetal term of that lever arm is a
        body-frame mean acceleration (measured with the optical truth: 4.8 m/s^2 on BROAD's fast translation
        16, 8.6 on 18, 4.9 on the fast rotations of 30) that, while it lasts, cannot be told from a bias of
        the accelerometer.  2 (motion with twice the prior's driving noise) was chosen on BROAD's 16, 18, 02,
        07, 15, 09 among 2 and 5 (without the EKF's zero-velocity update; with it held, no trial of the 22 was
        worse, 18 -0.27 deg, 15 -0.12).  The EKF holds the matrix error E with it; the smoother's refit holds
        both in the knot intervals whose normalised motion residual (over ``motion_tau``) exceeds this, reading
        them through the window's prior values;
    acc_matrix_std: 1-sigma at the start of each entry of the accelerometer's scale and misalignment error E (it
        reads (I + E) f + ba), unitless.  E is a state of the EKF and the smoother (constant; the EKF holds it
        with the bias in motion beyond ``acc_offset_hold``): gravity is D's reference, so an accelerometer error
        the model does not hold goes into D with a covariance that does not know it.  E is upper triangular (the
        prior :func:`acc_matrix_prior`: the body frame is the accelerometer's triad orthogonalised, so a rotation
        between the two triads is D's, as D is found against gravity read through that triad) and is learnt as
        gravity turns in the body.  0.003 (a factory-calibrated part's
        residual) was chosen on BROAD's tuning trials among 0.002, 0.003, 0.005 when E was a consider term;
        estimated with it, BROAD's tuning trials' EKF mean is the same (1.47 deg).  0.005 (the gyro's factory
        prior) was re-run on all 22 trials with E estimated: EKF 1.52 -> 1.58 deg, smoother 1.32 -> 1.37 (tuning
        trials 1.47 -> 1.54 and 1.19 -> 1.30; worse on 17 and 13 of the 22), so not taken; on the simulated
        10-min hand-held flights whose accelerometer is 0.5 % off per entry it took the D NEES from 15.4 / 14.6
        (EKF / smoother, above the band [9.9, 14.2]) to 9.6 / 8.7 (just below it): the overconfidence there is
        that accelerometer's error beyond this prior (bench/results/
        ekf_broad_acc_matrix_std_005.txt, ekf_flights_acc_matrix_std_005.txt).  A simulated
        hand-held accelerometer 0.5 % off in every entry gives a D NEES inside its band on 3-min flights (12.8);
    smoother_acc_bias: how the batch smoother treats the accelerometer's bias: "estimate" (a constant of the log,
        prior N(0, acc_offset_std^2), as the EKF's state) or "consider" (held at 0, its uncertainty carried in the
        covariance).  Estimated, on BROAD the smoother's mean total RMSE went from 1.62 to 1.48 deg (trials 10 and
        15, translation, 1.6-1.8 to 0.8-1.1; 16 0.86 to 0.99, 25 1.15 to 1.35) and, on simulated multicopter
        flights (thrust along body z, so the accelerometer's errors on that axis act as one constant bias that,
        considered, went into D), 10 of 19 flights ending with D further from the truth became none.  Chosen
        looking at all 11 BROAD trials (15 showed the need for the smoother's ``motion_tau`` widening);
    smoother_acc_matrix: the same for the accelerometer's matrix error E: "estimate" (the EKF's state, prior
        ``acc_matrix_std``) or "consider" (held at 0, its uncertainty carried).  Estimated, on simulated hand-held
        flights with an accelerometer 0.5 % off the smoother's NEES went 21.4 -> 14.6 and its D error ratio
        4.1x -> 5.3x; on BROAD its mean went 1.25 -> 1.32 deg (1.42 before the smoother held it, with the bias,
        in the intervals beyond ``acc_offset_hold`` as the EKF does: its E took 0.7-1.2 % on the fast
        translations, the EKF's 0.1-0.3 %);
    vel_std: stationary std of each world-frame velocity component, m/s (the Ornstein-Uhlenbeck prior that
        ties the tilt to gravity: linear acceleration is the derivative of a velocity this large);
    vel_tau: correlation time of the velocity, s;
    vel_aid_std: 1-sigma of a velocity aid's sample (GNSS velocity, NED), m/s, for the logs that carry one
        (``ImuLog.vel``; CSV columns ``vn,ve,vd``): at most one sample per update interval (EKF) or knot (smoother)
        is used, because a receiver's velocity errors are correlated over a fraction of a second; 0.1 is twice the
        typical speed accuracy of current u-blox receivers (0.05 m/s), a margin for that correlation and for
        multipath;
    declination_std: rad, 1-sigma of the magnetic declination, the heading of the reference field in the velocity
        aid's true-north frame: a state, opened when the first aid sample arrives (without an aid the world
        frame's north is the field's and the declination is not needed); 0.35 (20 deg) covers most inhabited
        places (the World Magnetic Model's declination is within +-20 deg between 60 S and 60 N, except near
        the magnetic poles);
    motion_tau: s; the velocity prior's driving noise is scaled by the mean normalised spread of the
        accelerometer's innovations about their recent mean over about this long (never below 1): vigorous
        motion widens the prior, so that only what survives it informs tilt and D, while a persistent
        innovation (an attitude error, one direction for seconds) does not (0: fixed prior);
    gap_ang_acc: rad/s^2, the angular acceleration that a gap in the samples hides: over a step longer than 1.5
        nominal sample intervals the held rate's rotation is uncertain by 1/2 gap_ang_acc (dt^2 - dt_nominal^2)
        (at most 0.5 rad) in every direction, so that the measurements after a dropout correct the attitude
        rather than D (10: a hand's rate of ~3 rad/s changing within ~0.3 s);
    mag_noise: magnetometer white noise, std per sample, magnetometer unit; None: 1 % of the field's norm;
    mag_heading_noise: heading error of the field that is not white per sample (indoor inhomogeneity,
        residual iron), as a density, rad*sqrt(s): a 3 deg error correlated over 2 s is ~0.1;
    mag_field_noise: the same for the 3-D field in mode "field", magnetometer unit*sqrt(s); None: 5 % of the
        field's norm;
    chi2_gate: probability of the innovation chi-square gate beyond which an update is down-weighted
        (its innovation covariance scaled up to the gate), not dropped;
    rest_rate_std: residual motion allowed at a detected rest, rad/s (the zero-rate update's noise floor);
    rest_quant_std: the error a rest's mean reading makes in the bias that no averaging removes, gyro output unit
        (0: none): a converter quieter than its step reads one rounded value throughout a rest, off the true rate
        by up to half a step (uniformly: step/sqrt(12)), and the same at every rest; noise enough to dither
        removes it (by exp(-2 pi^2 sigma^2/step^2), Sheppard).  :func:`noise_from_rest` measures it; the EKF
        lets b jump by it as a rest begins or ends, the smoother counts it as common to its N rest terms (each
        N times);
    sat_excess: 1-sigma of the rate beyond a clipped gyro axis's rail (``EKFOptions.gyro_rails``), as a share
        of the rail's distance from the bias, unitless: a hand that turns the sensor past its range does so for a
        few tens of ms, rarely at more than 1.5 times the range;
    stuck_rate_std: rad/s, 1-sigma of the rate a stuck gyro axis (``EKFOptions.gyro_stuck_time``) no longer reads,
        independent between update intervals: an order of magnitude of a hand's or a vehicle's rotation rate
        (the simulated hand-held motion's is 0.6 rad/s RMS per axis), not fitted;
    shock_rate: rad/s; a gyro sample out of line with both its neighbours (``x - (before + after) / 2`` on an
        axis) by more than this is a shock, a tap's ringing or a glitch on the bus, whose one sample does not
        stand for its interval's rotation: that rotation is unknown by the excursion and the interval changes
        neither D nor b (:func:`estimator.core.shock_axis`; 0: no test).  Smooth motion stays far inside it at
        every rate seen: at most 0.51 rad/s on BROAD's tuning trials (07, fast rotation, 285 Hz) against 5.7 on
        its tapping trial 25, where 5 samples exceed 2; on data not looked at when it was chosen, at most 1.29
        on BROAD's other untapped trials (06), 1.25 on the x-io hand-held log (100 Hz), 0.62 on the Xsens
        session (100 Hz), 0.42 on a PX4 flight (250 Hz), and 4.2 on BROAD's other tapping trial 24;
    zupt_std: velocity at a detected rest, m/s (the smoother's zero-velocity term; the EKF's only with
        ``EKFOptions.rest_zero_velocity``); 0: none (a vehicle cruising steadily looks like a rest to an IMU:
        its velocity is not zero);
    gravity: |g|, m/s^2.

    The smoother's robust loss: robust_loss ("cauchy", "huber" or "none"), acc_robust (its scale on the
    velocity-prior residuals, in standard deviations), mag_robust (the same for the 3-D field, mode "field";
    the heading's is ``EKFOptions.mag_heading_th``) and robust_refit (drop chi-square outliers and refit);
    mag_gate_rel (relative): the smoother uses a field sample only when its norm is within this of the
    reference's.
    """

    gyro_noise: float = 5e-4
    matrix_rw: float = 1e-6
    bias_rw: float = 1e-4
    acc_noise: float = 0.05
    acc_bias: float = 0.1
    acc_offset_std: float = 0.05
    acc_matrix_std: float = 0.003
    acc_offset_rw: float = 1e-4
    acc_offset_hold: float = 2.0
    vel_std: float = 0.5
    vel_tau: float = 0.3
    vel_aid_std: float = 0.1
    declination_std: float = 0.35
    motion_tau: float = 2.0
    gap_ang_acc: float = 10.0
    mag_noise: float | None = None
    mag_heading_noise: float = 0.1
    mag_field_noise: float | None = None
    chi2_gate: float = 0.999
    rest_rate_std: float = 0.003
    rest_quant_std: float = 0.0
    sat_excess: float = 0.5
    stuck_rate_std: float = 1.0
    shock_rate: float = 2.0
    zupt_std: float = 0.02
    gravity: float = 9.80665
    mag_gate_rel: float = 0.15
    robust_loss: str = "cauchy"
    acc_robust: float = 3.0
    mag_robust: float = 3.0
    robust_refit: bool = True
    smoother_acc_bias: str = "estimate"
    smoother_acc_matrix: str = "estimate"

    @classmethod
    def handheld(cls, **changes):
        """Hand-held motion (the default): a velocity within ~0.5 m/s that may change within ~0.3 s, so that a
        hand's acceleration of a few m/s^2 is motion (its integral, the velocity, stays bounded) and only a
        tilt error that persists over seconds is corrected; accelerometer errors of ~1 % of g (0.1 m/s^2)."""
        return replace(cls(), **changes)

    @classmethod
    def vehicle(cls, **changes):
        """A flying or driving vehicle without a velocity aid: speeds of several m/s, held for seconds and
        changed in a few, so the accelerometer informs the tilt only over longer times; a steady cruise looks
        like a rest, so no zero-velocity update; a bias random walk of 5e-5 rad/s/sqrt(s) (chosen with the
        simulated flights below, whose gyro's bias walks at the preset's own rate; not re-chosen on real flight
        logs since the hand-held default became 1e-4).

        A vehicle's velocity is not an Ornstein-Uhlenbeck process: it jumps between set points and holds them,
        so a prior with the velocity's true spread (3-4 m/s for the simulated multicopter of
        :class:`sim.motion.DroneConfig`) reads a held cruise as a tilt error and, through it, learns D_xx and
        D_yy from the wrong cause (2.5x overconfident there).  The prior is widened to 6 m/s with 3 s: chosen
        on 20 simulated 10-min flights (seed 0), it held on 20 others (seed 1) and on faster (12 m/s, 6 m/s^2)
        and slower (3 m/s) flights: no run ended with D further from the truth than its start."""
        return replace(cls(vel_std=6.0, vel_tau=3.0, bias_rw=5e-5, zupt_std=0.0), **changes)

    @classmethod
    def bench(cls, **changes):
        """A calibration session on a table or a turntable: slow, deliberate motion between rests."""
        return replace(cls(vel_std=0.2, vel_tau=0.3), **changes)

    def for_gyro_scale(self, scale):
        """This configuration for a gyro whose output is ``scale`` output units per rad/s (D's scale: 1 for
        rad/s, 57.3 for deg/s, the datasheet's counts per rad/s for a converter's counts): the three knobs given
        in the output unit, ``gyro_noise``, ``bias_rw`` and ``matrix_rw`` (D's drift), times ``scale``.  The
        presets' values are for a rad/s gyro; a log's own rest (:func:`noise_from_rest`) measures ``gyro_noise``
        in its unit anyway, but the random walks cannot be measured on it, and unscaled they would hold a counts
        gyro's bias and D ~30-200x stiffer, relative to its scale, than a rad/s one's."""
        scale = float(scale)
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"the gyro's scale must be a positive number of output units per rad/s, got {scale}")
        return replace(self, gyro_noise=self.gyro_noise * scale, bias_rw=self.bias_rw * scale,
                       matrix_rw=self.matrix_rw * scale)

    def to_dict(self):
        return asdict(self)


PROFILES = {"handheld": NoiseConfig.handheld, "vehicle": NoiseConfig.vehicle, "bench": NoiseConfig.bench}


@dataclass
class EKFOptions:
    """The filter's mechanics other than noise (:class:`estimator.ekf.GyroCalEKF`).

    update_rate: Hz of the measurement updates (accelerometer and magnetometer are averaged over each
        interval in the world frame);
    mag_mode: "heading" (default: the field corrects the heading only, never the tilt), "field" (the 3-D
        field in NED, for a well-calibrated magnetometer in a clean field) or "off";
    mag_ref: reference field in NED (magnetometer unit), or None: the field of the start-up window, whose
        horizontal part defines magnetic north;
    init_time: s, the start-up window: the gyro carries a provisional frame in which the accelerometer and
        magnetometer are averaged, then the frame is leveled and turned north (:func:`initcal.quaternion.level`);
        while the window's specific force shows linear acceleration beyond init_tilt_std g (| |mean f| - g |
        plus its spread: a log that starts moving) it goes on, to at most 10 init_time;
    init_tilt_std, init_heading_std: rad, 1-sigma of the attitude after the start-up (heading without a
        magnetometer: ``init_heading_std_no_mag``); the tilt's is at least the start-up window's linear
        acceleration over g (at most 0.5 rad: a log that starts moving);
    mag_norm_th (relative) and mag_dip_th (deg): a field whose norm or dip differs more from the reference's
        is disturbed and not used;
    mag_new_time, mag_new_first_time: s of steady field (norm and dip within the thresholds) while turning at
        more than mag_new_min_gyr (deg/s) after which a new field is accepted as the reference (the first
        time the start-up field has not yet been confirmed by any update: the shorter time);
    mag_max_rejection_time: s; after this much continuous rejection the field is used again, with its noise
        multiplied by mag_rejection_factor and without changing D or b (the heading must not drift forever);
    mag_ref_tau: s, how slowly the reference's norm and dip follow an undisturbed field;
    rest_th_gyr (deg/s), rest_th_acc (m/s^2), rest_min_t (s), rest_tau (s): a rest is when the calibrated rate
        and the specific force stay within these of their low-passed values (time constant rest_tau), the
        low-passed rate below rest_th_gyr, for rest_min_t;
    mag_heading_th: deg; a field whose heading differs from the filter's by more than this (and more than 3
        sigma of the filter's heading and the sensor noise) is disturbed too (mode heading);
    mag_bad_share: an interval is disturbed when more than this share of its samples, each on its own, fails
        the norm or dip test (a short disturbance averages into a mean that passes);
    mag_clear_time: s; after a disturbed interval the field is used again only once it has passed for this long
        without a break: a magnet that moves with the sensor adds a body-fixed field whose sum with the Earth's
        passes the norm and dip test in some orientations (with a wrong heading), for a fraction of a turn of a
        hand's rotation at 1-3 rad/s; 2 s is several such turns.  The length chosen from that, not fitted; what
        starts the wait (estimator.core._sustained_disturbance and the heading gate) was chosen comparing variants
        on BROAD's magnet trials 30, 31, 33-36 (README, "The magnet that moves with the sensor"); on the tuning
        trials it changes the EKF's mean by +0.01 deg (no tuning trial has such a magnet: 32's 1 cm one is never
        passed);
    mag_offset: fit the body-fixed field of a magnet riding with the sensor while a disturbance lasts (a sphere
        of the reference's norm through the body-frame samples, :func:`estimator.core._fit_offset`'s tests, whose
        thresholds are fractions of ``mag_norm_th`` chosen on BROAD's magnet trials and simulated magnets and
        steel) and, once it explains the field, use the corrected field for the heading (noise of a forced field,
        D and b held) until the raw field is the Earth's again (CAL2.json's ``n_mag_offsets`` counts the fits);
    mag_heading_reject_time: s; a field that keeps the first field's norm and dip (every sample) but whose
        heading the filter has rejected without a break for this long means the filter's heading drifted while
        the field was disturbed: its heading variance is re-opened by the disagreement and the field used as an
        average over this time (D and b held); such a field is never accepted as a new field;
    rest_zero_velocity: the EKF's rest update also measures zero velocity (``NoiseConfig.zupt_std``); off by
        default.  The velocity prior already bounds the velocity (with ``vel_tau`` 0.3 s it has decayed to 1 %
        by the time a rest is detected, 1.5 s in); the update adds that it is exactly zero, and through the
        velocity's correlation with the attitude, D and the accelerometer's bias a filter, which cannot revise
        the manoeuvre, turns the velocity error the manoeuvre left (from what the model lacks: shocks, a lever
        arm) into corrections of those: on BROAD's fast translation 16, D_yy -0.5 % and the accelerometer's
        bias -0.09 m/s^2 in the seconds the motion stopped, the heading 2 deg off through the tilt it left.  Off,
        BROAD's EKF mean 1.69 -> 1.63 deg (tuning -0.08, held-out +0.00, new -0.08), no trial more than 0.05
        deg worse.  The smoother keeps its zero-velocity term: it revises the whole manoeuvre with it (without,
        its fast-translation trials 16 and 18 went 0.99 -> 1.21 and 1.26 deg);
    mag_learns_matrix: let magnetometer updates change D (False: a consider update of D; the field is the
        least reliable sensor, and D is learnt from gravity and rests; b is learnt from both);
    declination: deg, positive east, the magnetic declination at the log's place (the World Magnetic Model's, from
        the aid's position), or None: estimated (prior ``NoiseConfig.declination_std``).  Only a log with a velocity
        aid needs it: the aid's frame is true north, the field's heading is then the declination.  On a vehicle
        whose tilts stay small, an unknown declination is confounded with the gyro's misalignment about its z
        axis (a heading error and that misalignment both turn the tilt by the tilt times the angle), so D_xy -
        D_yx is learnt only when it is given (with the model's error, :data:`DECLINATION_GIVEN_STD_DEG`);
    aid_heading_hold: deg; with a velocity aid, while the heading's 1-sigma exceeds this the accelerometer and
        the aid correct attitude and velocity only, not D, b or the accelerometer's bias: a heading error turns
        the accelerometer's horizontal velocity increments against the aid's, and a large one beyond what the
        error state's linearisation holds (without a magnetometer the heading starts unknown; with one, an
        unknown declination makes it uncertain by 20 deg), which would otherwise be read as tilt and D errors;
    align_heading_std: deg; without a field the heading is aligned from the aid alone (its horizontal velocity
        changes against the accelerometer's) once their sum makes it known to this, and the aid is used from then
        on (3: about 3 m/s of horizontal velocity change in quadrature for a 0.1 m/s aid);
    max_open_time: s; a hand-driven ``predict`` loop that has not closed an interval (``update``) for this
        long raises an error rather than silently stopping the corrections;
    gyro_rails: ``((lo_x, hi_x), (lo_y, hi_y), (lo_z, hi_z))`` in the gyro's output unit, or None (no rail): a
        raw sample at or beyond an axis's rail is clipped, its rate beyond unknown (``NoiseConfig.sat_excess``)
        and its interval does not change D, b or the accelerometer's bias.  ``gyrocal refine`` finds the rails
        in the log (:func:`gyrocal.checks.saturation_rails`); a datasheet's full-scale range gives them too;
    gyro_stuck_time: s; a gyro axis whose raw output repeats the sample before exactly for this long (and at
        least 20 samples), each time while another axis's output changes, is stuck (a frozen channel, a bus
        that repeats one register): its rate is then taken as zero and unknown (``NoiseConfig.stuck_rate_std``),
        its intervals change neither D nor b, until it changes again (CAL2.json's ``n_gyro_stuck`` counts the
        samples).  A sensor whose noise dithers its output repeats a value a few samples at most (runs of 1-9
        on BROAD, the x-io Fusion, VQF, PX4 and Xsens logs); a converter quieter than its step repeats one through rests and slow
        motion, so ``gyrocal refine`` sets None (no detection) for a log whose rest noise is below its step
        (:func:`estimator.config.stuck_time_for`; left on, BROAD's 22 public trials re-read by a 10-bit converter
        would have at most 1 % of their samples marked, trials 27 and 36).  None: no detection.
    """

    update_rate: float = 10.0
    mag_mode: str = "heading"
    mag_ref: tuple | None = None
    init_time: float = 0.2
    init_tilt_std: float = 0.05
    init_heading_std: float = 0.1
    init_heading_std_no_mag: float = 1.0
    mag_norm_th: float = 0.1
    mag_dip_th: float = 10.0
    mag_new_time: float = 20.0
    mag_new_first_time: float = 5.0
    mag_new_min_gyr: float = 20.0
    mag_max_rejection_time: float = 60.0
    mag_rejection_factor: float = 2.0
    mag_ref_tau: float = 30.0
    rest_th_gyr: float = 2.0
    rest_th_acc: float = 0.5
    rest_min_t: float = 1.5
    rest_tau: float = 0.5
    max_open_time: float = 10.0
    mag_learns_matrix: bool = False
    mag_heading_th: float = 10.0
    mag_heading_reject_time: float = 10.0
    mag_bad_share: float = 0.2
    mag_clear_time: float = 2.0
    mag_offset: bool = True
    rest_zero_velocity: bool = False
    declination: float | None = None
    aid_heading_hold: float = 10.0
    align_heading_std: float = 3.0
    gyro_rails: tuple | None = None
    gyro_stuck_time: float | None = 0.25

    def to_dict(self):
        d = asdict(self)
        if d["gyro_rails"] is not None:
            d["gyro_rails"] = [list(map(float, r)) for r in d["gyro_rails"]]
        if d["mag_ref"] is not None:
            d["mag_ref"] = [float(v) for v in d["mag_ref"]]
        return d


#: deg, 1-sigma of a declination given (``EKFOptions.declination``): the World Magnetic Model's global error
#: (about 0.4 deg RMS, more near iron and the poles)
DECLINATION_GIVEN_STD_DEG = 0.5


def config_from_dict(cls, d, what):
    """``cls(**d)`` with a clear error for unknown keys (``what`` names the dict in the message)."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{what}: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(names))}")
    return cls(**d)


# ---------------------------------------------------------------------------------------------- the prior
#: 1-sigma of a MEMS gyro's scale factor and cross-axis terms, relative, as shipped (factory-trimmed, the
#: driver applying the datasheet sensitivity): current parts specify a sensitivity tolerance of +-0.5 %
#: (TDK ICM-42688-P) to +-1 % (Bosch BMI088, ST LSM6DSO) and cross-axis sensitivity of +-1 %; read as 1-2 sigma.
#: A wider prior lets unmodelled motion leak into D on hand-held logs (BROAD: a 1 % prior moves D by up to
#: 2 % on a gyro whose scale is right); a gyro known to be further off is calibrated first (gyrocal
#: calibrate, then refine --init) or started with --nominal-scale.
FACTORY_SCALE_STD = 0.005
FACTORY_CROSS_STD = 0.005
#: 1-sigma of a datasheet *nominal* scale for a raw-counts log (``--nominal-scale``): older and analogue
#: gyros (ADXRS, LPR/LPY, IDG) specify +-6 %..+-10 % sensitivity tolerance.
NOMINAL_SCALE_STD = 0.05
NOMINAL_CROSS_STD = 0.02
#: 1-sigma of the zero-rate offset, rad/s: MEMS datasheets give +-1..+-5 deg/s at 25 degC.
FACTORY_BIAS_STD = 0.05


def factory_prior(matrix, scale_std=FACTORY_SCALE_STD, cross_std=FACTORY_CROSS_STD, bias_std=FACTORY_BIAS_STD):
    """The broad prior on (D, b), 12x12 covariance ordered D row-major then b (:data:`initcal.PARAMETER_NAMES`).

    ``matrix`` is the starting D (its mean |diagonal| is the gyro's scale, output unit per rad/s: the prior
    scales with it, so a counts gyro gets the same relative prior); ``scale_std`` and ``cross_std`` are relative
    1-sigma of D's diagonal and off-diagonal entries, ``bias_std`` rad/s.  Used by the EKF and the smoother.
    """
    scale = float(np.mean(np.abs(np.diag(np.asarray(matrix, dtype=float)))))
    std = np.full(12, cross_std * scale)
    std[[0, 4, 8]] = scale_std * scale
    std[9:] = bias_std * scale
    return np.diag(std**2)


#: (9,) which entries of a row-major vec(E) are free: the upper triangle with the diagonal (imu_tk's and
#: :mod:`initcal.accelcal`'s convention: the body x axis on the accelerometer's x axis, the body y axis in its
#: x-y plane); the three below the diagonal would be a rotation of the whole triad, which no reference sees
ACC_MATRIX_FREE = np.array([i <= j for i in range(3) for j in range(3)])


def acc_matrix_prior(std):
    """The prior covariance (9, 9) of the accelerometer's scale and misalignment error E (it reads
    ``(I + E) f + ba``, row-major vec), ``std`` unitless, the 1-sigma of each entry of a sensor's matrix error in
    its package's axes: E is upper triangular, because the body frame is the accelerometer's own triad
    orthogonalised (:mod:`initcal.model`), so a rotation between the accelerometer's and the gyro's triads is
    D's, not E's.  Taking the triad's rotation out of ``I + E_pkg`` (``= U Q``) leaves ``U ~ I + E_pkg - W``
    with W antisymmetric: the diagonal keeps ``E_pkg``'s (variance std^2), each entry above it the sum of the
    two cross-axis terms ``E_ij + E_ji`` (2 std^2), those below it 0 with no variance."""
    var = np.where(ACC_MATRIX_FREE, 2.0 * float(std) ** 2, 0.0)
    var[[0, 4, 8]] = float(std) ** 2
    return np.diag(var)


def acc_prior(noise):
    """The prior covariance (12, 12) of the accelerometer's (ba, vec(E)) for the :class:`NoiseConfig` ``noise``:
    ba N(0, acc_offset_std^2) per axis (m/s^2), E upper triangular (:func:`acc_matrix_prior`)."""
    C = np.zeros((12, 12))
    C[:3, :3] = np.eye(3) * noise.acc_offset_std**2
    C[3:, 3:] = acc_matrix_prior(noise.acc_matrix_std)
    return C


def acc_prior_information(noise, floor=1e-6):
    """The information (12, 12) of :func:`acc_prior`, for the batch smoother: each 1-sigma no smaller than
    ``floor`` (0 holds the entry nearly fixed); E's entries below the diagonal, 0 by the body frame's definition,
    are held so, at ``floor``."""
    info = np.zeros((12, 12))
    info[:3, :3] = np.eye(3) / max(noise.acc_offset_std, floor) ** 2
    var = np.diag(acc_matrix_prior(max(noise.acc_matrix_std, floor)))
    info[3:, 3:] = np.diag(np.divide(1.0, var, out=np.full(9, 1.0 / floor**2), where=ACC_MATRIX_FREE))
    return info


def resolution(x):
    """The step of the lattice each column of ``x`` (N, k) is quantised to, in its unit: the smallest positive
    difference between two of its values (1 for a converter's counts, the LSB for a scaled fixed-point output, a
    negligible figure for floating-point data).  NaN are ignored; a constant column gives 0."""
    x = np.asarray(x, dtype=float)
    x = x[:: max(1, len(x) // 200_000)]  # a subsample's smallest step is the lattice's on any real log
    out = np.zeros(x.shape[1])
    for k in range(x.shape[1]):
        v = np.unique(x[np.isfinite(x[:, k]), k])
        # steps far below the values' magnitude are a scaled lattice's floating-point rounding, not its step
        steps = np.diff(v)
        steps = steps[steps > 1e-9 * max(float(np.abs(v).max()), 1e-300)] if len(v) else steps
        out[k] = steps.min() if len(steps) else 0.0
    return out


def stuck_time_for(gyro, rest_info=None):
    """``EKFOptions.gyro_stuck_time`` for a log's raw ``gyro`` (N, 3, output unit): the default where its noise
    dithers the output, None (no stuck-axis detection) where it may not: a converter quieter than its step
    reads one value through a rest and through slow motion on an axis, which would be taken for stuck.
    ``rest_info``: :func:`noise_from_rest`'s info; with a measured rest the rule is on when the rest's noise
    is at least one step on every axis (BROAD 1.4-1.9 steps, Xsens counts 27; the imucal Ferraris session
    0.8-0.9, BROAD's gyro read by a 10-bit converter 1/6: off); without one, only for an output whose step is
    floating-point rounding (below 1e-6 of its largest value)."""
    g = np.asarray(gyro, dtype=float)
    info = rest_info or {}
    # the step noise_from_rest found in the same log, else found here
    step = np.asarray(info["gyro_resolution"], dtype=float) if "gyro_resolution" in info else resolution(g)
    rest_std = info.get("gyro_rest_std")
    if rest_std is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            dither = np.where(step > 0, np.asarray(rest_std, dtype=float) / np.where(step > 0, step, 1.0), np.inf)
        on = bool(np.all(dither >= 1.0))
    else:
        big = np.nanmax(np.abs(g), axis=0) if len(g) else np.zeros(3)
        on = bool(np.all(step <= 1e-6 * big))
    return EKFOptions.gyro_stuck_time if on else None


def _rest_std(rest, step):
    """Mean over the axes of the per-sample noise of the rest's samples ``rest`` (n, k), never below the
    quantisation noise ``step / sqrt(12)`` (``step``: :func:`resolution` of the whole column; a converter whose
    noise is below one step reads a constant at rest, yet errs by up to half a step, uniformly, as soon as the
    input moves)."""
    return float(np.mean(np.maximum(np.std(rest, axis=0), step / math.sqrt(12.0))))


def _rest_quantisation(rest, step):
    """Mean over the axes of the bias error the rest's rounded readings ``rest`` (n, 3) leave after averaging
    (see ``NoiseConfig.rest_quant_std``): step/sqrt(12) damped by the dither of the rest's own noise."""
    std = np.std(rest, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        damp = np.where(step > 0, np.exp(-2.0 * math.pi**2 * std**2 / np.where(step > 0, step, 1.0) ** 2), 0.0)
    return float(np.mean(step / math.sqrt(12.0) * damp))


def _drifts_like_noise(rest, rate, step, block_s=0.25, max_ratio=2.0):
    """Whether the gyro samples ``rest`` (n, 3) of a candidate rest are still: on every axis the spread of their
    ``block_s`` means is within ``max_ratio`` of white noise's (the samples' std / sqrt(block length)) plus one
    quantisation ``step`` (per axis: a converter quieter than its step reads a constant, and steps by a count
    where a slow drift crosses a rounding edge).  A rest's ratio is 0.8-1.2 (BROAD's 22 start rests, the VQF,
    Fusion and Xsens logs); motion that the start-up bound let through (BROAD cut mid-motion) 2-8 on some axis.
    Unit-free, so a counts, deg/s or rad/s log is judged alike."""
    nb = max(2, int(round(block_s * rate)))
    k = len(rest) // nb
    if k < 4:
        return True
    means = rest[:k * nb].reshape(k, nb, -1).mean(axis=1)
    white = np.std(rest, axis=0) / math.sqrt(nb)
    return bool(np.all(np.std(means, axis=0) <= max_ratio * white + np.asarray(step, dtype=float)))


def _without_rest(base: NoiseConfig, step, rate):
    """``base`` with what the gyro's quantisation ``step`` (per axis, output unit) alone says, for a log without
    a rest to measure on: white noise never below step/sqrt(12) per sample, and a rest's bias error
    (``rest_quant_std``) step/sqrt(12) undamped, the bound for a converter whose dither is unknown (a later rest
    reads one rounded value, off the offset motion shows by up to half a step: held to the bias learnt in
    motion, that difference is integrated as a rotation for as long as the rest lasts).  For floating-point
    data the step is negligible and ``base`` comes back unchanged in effect."""
    q = float(np.mean(step)) / math.sqrt(12.0)
    return replace(base, gyro_noise=max(base.gyro_noise, q / math.sqrt(rate)),
                   rest_quant_std=max(base.rest_quant_std, q))


def still_offset(log, rate_band, min_s=1.0, acc_band=0.1, step=None):
    """The gyro's offset read where ``log`` is stillest, for a log without a rest at its start: the longest run of
    ``min_s`` windows over which every raw gyro axis spans at most ``2 rate_band`` (output unit) and moves its
    level by at most ``rate_band`` (first against last quarter), and the accelerometer's level by at most
    ``acc_band`` m/s^2 on every axis.  ``rate_band`` is the rest detector's threshold in the output unit
    (``EKFOptions.rest_th_gyr`` times the nominal scale): a window that passes may hide a rotation steady at
    up to about that much, so that is the offset's 1-sigma (never below the step's step/sqrt(12); ``step``
    per axis, output unit, as :func:`noise_from_rest`'s info has it; None: found here).  Returns
    ``{"offset": (3,), "std": float, "t0": s, "t1": s}`` or None (no such window).  Frames: body (raw)."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d, uniform_filter1d

    t = np.asarray(log.t, dtype=float)
    g = np.asarray(log.gyro, dtype=float)
    a = np.asarray(log.acc, dtype=float)
    if len(t) < 20 or not np.all(np.isfinite(g)):
        return None
    rate = (len(t) - 1) / (t[-1] - t[0])
    w = int(round(min_s * rate))
    q = max(1, w // 4)
    if len(t) < w + 1 or w < 8:
        return None
    span = maximum_filter1d(g, w, axis=0) - minimum_filter1d(g, w, axis=0)
    lo, hi = w // 2, w - w // 2  # a centred window of w samples covers [i - lo, i + hi)
    ok = np.zeros(len(t), dtype=bool)
    centre = np.arange(lo, len(t) - hi + 1)
    ok[centre] = np.all(span[centre] <= 2.0 * rate_band, axis=1)
    gm = uniform_filter1d(g, q, axis=0)  # quarter-window means, centred
    am = uniform_filter1d(np.where(np.isfinite(a), a, np.nanmedian(a, axis=0)), q, axis=0)
    first, last = centre - lo + q // 2, centre + hi - q + q // 2
    ok[centre] &= np.all(np.abs(gm[last] - gm[first]) <= rate_band, axis=1)
    ok[centre] &= np.all(np.abs(am[last] - am[first]) <= acc_band, axis=1)
    if not ok.any():
        return None
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    runs = edges.reshape(-1, 2)
    i0, i1 = runs[np.argmax(runs[:, 1] - runs[:, 0])]
    k0, k1 = max(0, i0 - lo), min(len(t), i1 - 1 + hi)
    step = float(np.mean(resolution(g) if step is None else np.asarray(step, dtype=float)))
    return {"offset": g[k0:k1].mean(axis=0), "std": max(float(rate_band), step / math.sqrt(12.0)),
            "t0": float(t[k0] - t[0]), "t1": float(t[k1 - 1] - t[0])}


def noise_from_rest(log, seconds=20.0, base: NoiseConfig | None = None):
    """Gyro, accelerometer and magnetometer white noise measured on a rest at the start of ``log``.

    The rest is the longest prefix (at most ``seconds``) over which the gyro stays within 5 sigma of its mean
    (sigma from the first 0.5 s, robustly); shorter than 2 s: only the step is known, and ``base`` comes back
    with ``gyro_noise`` raised to the step's own and ``rest_quant_std`` at its undamped bound
    (:func:`_without_rest`; ``info`` then has ``rest_s`` and ``gyro_resolution``).  A prefix whose slow drift is
    beyond its noise's (:func:`_drifts_like_noise`: a log that starts in motion) is no rest either (``info``
    adds ``rest_rejected_s``, its length).  Returns
    ``(noise, info)``: ``noise`` is ``base`` with ``gyro_noise`` (output unit/sqrt(Hz)), ``acc_noise`` (m/s^2
    per sample), ``mag_noise`` (magnetometer unit per sample) and ``rest_quant_std`` (gyro output unit)
    replaced by the measured values (never below the quantisation noise of the data, :func:`resolution` /
    sqrt(12)), ``info`` says what was measured (``rest_s``, the rest's mean gyro ``gyro_mean`` in output units:
    the bias at rest, ``gyro_rest_std``: its per-sample std per axis, ``gyro_resolution``: its step per axis,
    output units).
    """
    base = base or NoiseConfig()
    t = np.asarray(log.t, dtype=float)
    if len(t) < 20:
        return base, {"rest_s": 0.0}
    rate = (len(t) - 1) / (t[-1] - t[0])
    g = np.asarray(log.gyro, dtype=float)
    n0 = max(5, int(0.5 * rate))
    head = g[:n0]
    med = np.median(head, axis=0)
    mad = np.median(np.abs(head - med), axis=0) * 1.4826
    floor = np.maximum(mad, 1e-12 + 1e-6 * np.abs(med))
    # a quantised output steps by a count or two at rest: that is not motion
    step = resolution(g)
    bound = np.maximum(np.maximum(8 * floor, 3 * np.abs(np.diff(head, axis=0)).max(axis=0)), 2.5 * step)
    dev = np.abs(g[: int(seconds * rate)] - med) > bound
    moving = np.flatnonzero(dev.any(axis=1))
    end = int(moving[0]) if len(moving) else min(len(t), int(seconds * rate))
    # step back from the first motion so that the rest does not include its onset
    end = max(0, end - int(0.5 * rate))
    if end < 2 * rate:
        return _without_rest(base, step, rate), {"rest_s": float(end / rate), "gyro_resolution": step.tolist()}
    sl = slice(0, end)
    if not _drifts_like_noise(g[sl], rate, step):
        # a log that starts moving widens the head's spread, and so the bound, to the motion's own
        return _without_rest(base, step, rate), {"rest_s": 0.0, "gyro_resolution": step.tolist(),
                                                 "rest_rejected_s": float(end / rate)}
    changes = {"gyro_noise": _rest_std(g[sl], step) / math.sqrt(rate),
               "rest_quant_std": _rest_quantisation(g[sl], step)}
    acc = np.asarray(log.acc, dtype=float)
    if np.all(np.isfinite(acc[sl])):
        changes["acc_noise"] = max(_rest_std(acc[sl], resolution(acc)), 1e-4)
    if getattr(log, "mag", None) is not None:
        m = np.asarray(log.mag, dtype=float)
        m_rest = m[sl][np.all(np.isfinite(m[sl]), axis=1)]  # a slower magnetometer's rows without a reading
        if len(m_rest) > 10:
            changes["mag_noise"] = max(_rest_std(m_rest, resolution(m)),
                                       1e-3 * float(np.median(np.linalg.norm(m_rest, axis=1))))
    info = {"rest_s": float((t[end - 1] - t[0])), "gyro_mean": np.mean(g[sl], axis=0).tolist(),
            "gyro_rest_std": np.std(g[sl], axis=0).tolist(), "gyro_resolution": step.tolist(), **changes}
    return replace(base, **changes), info
