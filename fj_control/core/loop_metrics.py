"""
Loop-timing statistics: what each node's ``~/loop_timing`` telemetry says about its loop.

The sibling of :mod:`fj_control.core.metrics` for timing (pure numpy, no rclpy): ``fj-analyze``
computes the per-node figures of a bag with :func:`loop_timing_statistics` and ``fj-bench``
takes its graph figures from the same results, so a figure means the same in both. Columns
are those of :data:`fj_control.config.topics.TIMING_COLUMNS` (all in s):

=========================  ==============================================================
key                        meaning
=========================  ==============================================================
``periods``                periods with a finite, positive ``period`` value
``rate_hz``                achieved rate: 1 / mean period
``period_p50|p99|max``     distribution of the steady-clock time between periods, s
``late_factor``            a period longer than ``late_factor`` x nominal is late (1.2)
``late_periods``           number of late periods
``late_share``             late periods / periods (None without a nominal period)
``input_age_p50|p99|max``  ``time`` minus the stamp of the input used, s (free-running)
``latency_p50|p99|max``    joint-state stamp to torque_command publish, s (controller)
``long_periods``           periods longer than ``long_period`` (5 ms: a command gap)
``long_period_spans``      the first :data:`MAX_LISTED_SPANS` of them as ``[start, end]``
                           (``time`` of the period's end minus its length; system clock,
                           s); None without a ``time`` column
=========================  ==============================================================

Each distribution also has ``_min``, ``_mean`` and ``_samples`` (finite values used): a
node writes NaN where it had no input yet, and those rows count in no distribution.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

# np.percentile imports numpy.ma on its first call, which takes longer than a control period:
# imported with this module instead, so that a running loop's first statistics (a node's
# first /diagnostics, about a second after its start: in the start transient) do not stall it.
import numpy.ma  # noqa: F401

#: A control period longer than this many nominal periods is late (issue 6's target).
LATE_FACTOR = 1.2
#: A period longer than this, s, is a long one: issue 14 counts command gaps over 5 ms.
LONG_PERIOD = 0.005
#: At most this many long periods are listed with their spans (the count is complete).
MAX_LISTED_SPANS = 100
#: Columns whose distribution is reported, besides ``period``.
DISTRIBUTIONS = ('input_age', 'latency')


def distribution(values: np.ndarray, prefix: str) -> dict[str, Any]:
    """
    ``<prefix>_samples|min|p50|p99|max|mean`` of the finite values (None when there are none).

    Percentiles are numpy's default (linear interpolation between order statistics).
    """
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    out: dict[str, Any] = {f'{prefix}_samples': int(x.size)}
    if x.size == 0:
        out.update({f'{prefix}_{k}': None for k in ('min', 'p50', 'p99', 'max', 'mean')})
        return out
    p50, p99 = np.percentile(x, [50.0, 99.0])
    out.update({f'{prefix}_min': float(x.min()), f'{prefix}_p50': float(p50),
                f'{prefix}_p99': float(p99), f'{prefix}_max': float(x.max()),
                f'{prefix}_mean': float(x.mean())})
    return out


def late_periods(periods: np.ndarray, nominal_period: float,
                 late_factor: float = LATE_FACTOR) -> int:
    """Count the periods longer than ``late_factor * nominal_period``."""
    p = np.asarray(periods, dtype=float)
    return int(np.count_nonzero(p > late_factor * nominal_period))


def loop_timing_statistics(columns: Mapping[str, np.ndarray], nominal_period: float | None,
                           late_factor: float = LATE_FACTOR) -> dict[str, Any]:
    """
    Compute the figures of the module table for one node.

    Parameters
    ----------
    columns
        Column name -> values (one per period), e.g. from a node's concatenated batches.
        ``period`` is needed for the rate and lateness; ``input_age`` and ``latency`` are
        reported when present.
    nominal_period
        1 / rate_hz of the node, s; None: no lateness figures.
    late_factor
        Lateness threshold in nominal periods.

    Returns
    -------
    dict
        JSON types only (floats, ints, None).

    """
    every_period = np.asarray(columns.get('period', ()), dtype=float)
    valid_period = np.isfinite(every_period) & (every_period > 0)
    period = every_period[valid_period]
    out: dict[str, Any] = {'periods': int(period.size),
                           'rate_hz': float(1.0 / period.mean()) if period.size else None,
                           'nominal_period': nominal_period}
    out.update({k: v for k, v in distribution(period, 'period').items()
                if k != 'period_samples'})
    valid = nominal_period is not None and nominal_period > 0 and period.size > 0
    late = late_periods(period, nominal_period, late_factor) if valid else None
    out.update({'late_factor': late_factor, 'late_periods': late,
                'late_share': late / period.size if valid else None})
    long = valid_period & (every_period > LONG_PERIOD)
    out['long_periods'] = int(np.count_nonzero(long))
    end = np.asarray(columns.get('time', ()), dtype=float)
    if end.shape == every_period.shape:
        index = np.nonzero(long)[0][:MAX_LISTED_SPANS]
        out['long_period_spans'] = [[float(end[i] - every_period[i]), float(end[i])]
                                    for i in index]
    else:
        out['long_period_spans'] = None
    for name in DISTRIBUTIONS:
        if name in columns:
            out.update(distribution(columns[name], name))
    return out
