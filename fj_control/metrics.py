"""
Tracking, prescribed-performance and effort metrics of one run.

The one metrics module: ``fj-simulate --metrics`` and ``fj-analyze`` both call
:func:`compute_metrics` on sampled signals (one sample per control period). Errors are in rad,
torques in N m, times in s.

=============================  =============================================================
key                            meaning
=============================  =============================================================
``max_abs_error``              max |e| over the run
``max_abs_error_after_T1``     max |e| over t >= T1 (T1 = the performance settling time)
``rms_error_after_T1``         RMS of e over t >= T1
``rms_error_after_2s``         RMS of e over t >= 2 s
``iae``                        integral of |e| dt (rectangle rule on the samples)
``bound_held``                 |e| < rho at every sample
``min_bound_margin``           min (rho - |e|); negative where the bound was lost
``first_bound_exit_time``      first t with |e| >= rho, or None
``bound_violation_samples``    number of samples with |e| >= rho
``max_abs_torque``             max |tau|
``rms_torque``                 RMS of tau
``diverged``                   a non-finite value, or |e| > ``divergence_error`` at any sample
``divergence_time``            first such t, or None
``estimator_rms_error_link``   RMS(delta1_hat - delta1), where the truth is known
``estimator_rms_error_motor``  RMS(delta2_hat - delta2), where the truth is known
``estimator_rms_error_*_after_T1``  the same over t >= T1
=============================  =============================================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

DIVERGENCE_ERROR = math.pi


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _first_time(time: np.ndarray, mask: np.ndarray) -> float | None:
    return float(time[np.argmax(mask)]) if mask.any() else None


def compute_metrics(time: np.ndarray, error: np.ndarray, bound: np.ndarray,
                    torque: np.ndarray, settling_time: float, *,
                    disturbance: tuple[np.ndarray, np.ndarray] | None = None,
                    disturbance_estimate: tuple[np.ndarray, np.ndarray] | None = None,
                    divergence_error: float = DIVERGENCE_ERROR) -> dict[str, Any]:
    """
    Compute the metrics of the table above.

    Parameters
    ----------
    time, error, bound, torque
        Equal-length arrays: sample time (s, from the controller start), e = q - y_d (rad),
        rho (rad), torque command (N m).
    settling_time
        T1 of the performance function, s.
    disturbance, disturbance_estimate
        (delta1, delta2) true and estimated, N m, on the same samples; both or neither.
    divergence_error
        |e| beyond which the run counts as diverged, rad.

    Raises
    ------
    ValueError
        If the arrays are empty or of different lengths.

    """
    time, error = np.asarray(time, float), np.asarray(error, float)
    bound, torque = np.asarray(bound, float), np.asarray(torque, float)
    n = time.size
    if n == 0:
        raise ValueError('no samples to compute metrics on')
    if not error.size == bound.size == torque.size == n:
        raise ValueError(f'signal lengths differ: time {n}, error {error.size}, '
                         f'bound {bound.size}, torque {torque.size}')
    abs_e = np.abs(error)
    finite = np.isfinite(error) & np.isfinite(torque)
    after_t1 = time >= settling_time
    after_2s = time >= 2.0
    with np.errstate(invalid='ignore'):
        outside = ~(abs_e < bound)
        bad = ~finite | (abs_e > divergence_error)
    dt = np.diff(time)
    step = float(np.median(dt)) if dt.size else 0.0
    result: dict[str, Any] = {
        'samples': int(n),
        'duration': float(time[-1] - time[0]),
        'settling_time': float(settling_time),
        'max_abs_error': float(np.max(abs_e)),
        'max_abs_error_after_T1': float(np.max(abs_e[after_t1])) if after_t1.any() else None,
        'rms_error_after_T1': _rms(error[after_t1]),
        'rms_error_after_2s': _rms(error[after_2s]),
        'iae': float(np.sum(abs_e) * step),
        'bound_held': bool(not outside.any()),
        'min_bound_margin': float(np.min(bound - abs_e)),
        'first_bound_exit_time': _first_time(time, outside),
        'bound_violation_samples': int(np.count_nonzero(outside)),
        'max_abs_torque': float(np.max(np.abs(torque))),
        'rms_torque': _rms(torque),
        'diverged': bool(bad.any()),
        'divergence_time': _first_time(time, bad),
    }
    if (disturbance is None) != (disturbance_estimate is None):
        raise ValueError('give both disturbance and disturbance_estimate, or neither')
    if disturbance is not None and disturbance_estimate is not None:
        result['estimator_rms_error_link'] = _rms(np.asarray(disturbance_estimate[0])
                                                  - np.asarray(disturbance[0]))
        result['estimator_rms_error_motor'] = _rms(np.asarray(disturbance_estimate[1])
                                                   - np.asarray(disturbance[1]))
        # The start-up transient dominates the whole-run figure; after T1 shows the steady
        # estimation quality.
        result['estimator_rms_error_link_after_T1'] = _rms(
            np.asarray(disturbance_estimate[0])[after_t1] - np.asarray(disturbance[0])[after_t1])
        result['estimator_rms_error_motor_after_T1'] = _rms(
            np.asarray(disturbance_estimate[1])[after_t1] - np.asarray(disturbance[1])[after_t1])
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in result.items()}


def run_metrics(run: Any) -> dict[str, Any]:
    """Metrics of an offline :class:`fj_sim.offline.SimulationRun` (truth included)."""
    s = run.signals
    return compute_metrics(
        s['time'], s['error'], s['bound'], s['torque_command'], run.settling_time,
        disturbance=(s['link_disturbance'], s['motor_disturbance']),
        disturbance_estimate=(s['link_disturbance_estimate'], s['motor_disturbance_estimate']))
