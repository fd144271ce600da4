"""
One bag's analysis: the run metrics, the prescribed-performance check, effort, loop health.

Time base (the same for every figure and metric of a bag). The controller's steps come from
its ``controller/performance`` batches: a row per step answered, with the stamp of the joint
state it answered, its error, bounds and torque, so nothing needs pairing; t = stamp minus
the first row's stamp (t = 0 at the joint state of the controller's first output), and the
other topics' samples are placed at their log time (the recorder's receive time; a simulated
bag's step time) minus that stamp. A bag without the batches (``telemetry: per_step``
recordings, and recordings older than the batches) gives the steps by ``tracking_error``,
``performance_bound`` and ``torque_command``, published together every period: t = log time
minus the log time of the first ``tracking_error``; each ``tracking_error`` sample is paired
with the ``performance_bound`` and ``torque_command`` messages nearest to it in log time,
within half a control period (unpaired samples are left out and counted). In a lockstep bag
the log time is the ``/clock`` in force when the recorder received the message, which can be
a step off either way, so there the k-th messages of the three topics are paired (when their
counts agree) and, when ``/clock`` has one evenly spaced step per sample, t is the step grid.
``Float64`` has no header, so log time (or order) is all these three share. The estimator
errors pair ``disturbance_estimate`` with ``disturbance_true`` by header stamp (both carry
the stamp of the joint state they belong to), on t = stamp minus the stamp of the joint
state of the controller's first output. A simulated bag (``fj-simulate --bag``) logs every
message at its step time t_k, so its t is the simulator's.

Parameters come from the bag's ``parameters/controller`` metadata record (written by
``fj-simulate``; the recorder writes ``parameters/<namespace>/controller``, see
:func:`node_record`): ``performance.settling_time`` (T1; 0.5 s with a note when absent),
``torque_limit`` (the plant's when it is lower), ``rate_hz`` and the joint names; options
override them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from fj_control.bag import BagSummary, open_bag
from fj_control.config.topics import (
    DISTURBANCE_TRUE_TOPIC,
    PERFORMANCE_COLUMNS,
    PERFORMANCE_TOPIC,
    TIMED_NODES,
    TOPICS,
)
from fj_control.core.loop_metrics import loop_timing_statistics
from fj_control.core.metrics import (
    compute_metrics,
    estimator_metrics,
    expected_message_count,
    hold_durations,
    interval_statistics,
    latency_statistics,
    saturation_metrics,
    state_latencies,
    widening_metrics,
)
from fj_control.tools.analyze.cdr import (
    decode_diagnostics,
    decode_float64,
    decode_joint_states,
    decode_timing,
    JointStates,
)
from fj_control.tools.analyze.load import RawTopic, read_topics

#: The per-step topics a bag without performance batches needs (telemetry per_step, older
#: recordings); ``torque_command`` is needed for the latency either way.
REQUIRED = ('tracking_error', 'performance_bound', 'torque_command')
#: The per-sample JointState of the true disturbances in recordings before 2026-12-22.
LEGACY_TRUTH = 'disturbance_true'
SIGNAL_TOPICS = (PERFORMANCE_TOPIC,) + REQUIRED + ('widened_bound', 'joint_states',
                                                   'reference', 'disturbance_estimate',
                                                   DISTURBANCE_TRUE_TOPIC, LEGACY_TRUTH)
#: Estimate and truth are paired within this of each other's stamp.
STAMP_TOLERANCE_NS = 1_000
TIMING_TOPICS = tuple(f'{node}/loop_timing' for node in TIMED_NODES)
DIAGNOSTICS_TOPIC = '/diagnostics'
TELEMETRY_TOPICS = TIMING_TOPICS + (DIAGNOSTICS_TOPIC,)
#: Topics that do not carry a message per control period.
BATCHED_TOPICS = TELEMETRY_TOPICS + (PERFORMANCE_TOPIC, DISTURBANCE_TRUE_TOPIC)
OFFLINE = 'no loop telemetry offline (fj-simulate)'
OPTIONAL = {DISTURBANCE_TRUE_TOPIC: 'published by the simulated plant only',
            '/clock': 'published in lockstep runs only',
            **{name: OFFLINE for name in TELEMETRY_TOPICS}}
#: Diagnostics counters shown in the report (all values are in analysis.json).
KEY_COUNTERS = ('rate_hz', 'period_p99_ms', 'input_age_p99_ms', 'fault')
DEFAULT_SETTLING_TIME = 0.5
DEFAULT_JOINTS = ('fj_link', 'fj_motor')
CONTROLLER_RECORD = 'parameters/controller'
TIME_BASE_BATCHED = ('t = joint-state stamp of each controller/performance row minus the '
                     "first row's; other topics at log time minus that stamp; estimator "
                     'errors on disturbance_estimate and disturbance_true paired by header '
                     'stamp')
TIME_BASE = ('t = log time minus the log time of the first tracking_error message; '
             'tracking_error, performance_bound and torque_command paired by nearest log time '
             '(within half a control period; lockstep: by order, t on the step grid); '
             'estimator errors on disturbance_estimate and disturbance_true paired by header '
             'stamp')


class AnalysisError(Exception):
    """A bag that can be read but not analysed (missing or ambiguous topics, no samples)."""


class MissingTopicsError(AnalysisError):
    """The bag lacks topics the metrics need."""


@dataclass
class BagAnalysis:
    """
    The analysis of one bag.

    Attributes
    ----------
    label
        Name in reports and comparison tables.
    path
        The bag as given.
    results
        Everything written to ``analysis.json`` (JSON types only).
    series
        Arrays for the plots (see :func:`analyze_bag`).

    """

    label: str
    path: Path
    results: dict[str, Any]
    series: dict[str, Any] = field(default_factory=dict, repr=False)


def default_label(path: Path | str) -> str:
    """Label of a bag: its directory name, or the stem of a bare ``.mcap`` file."""
    path = Path(path)
    return path.stem if path.suffix == '.mcap' else (path.resolve().name or str(path))


def _strip(name: str) -> str:
    return name.lstrip('/')


def resolve_topics(names: Iterable[str], namespace: str | None = None) -> dict[str, str]:
    """
    Map each topic of the contract to the bag's topic name.

    A contract name is relative (``joint_states``); a recording may hold it as
    ``joint_states`` (fj-simulate), ``/joint_states`` or ``/ns/joint_states``. With a
    namespace only ``ns/name`` matches; without, an exact match, else the one topic ending
    in ``/name``.

    Raises
    ------
    AnalysisError
        If a name matches several topics (choose a ``namespace``).

    """
    names = list(names)
    out: dict[str, str] = {}
    for want in [t.name for t in TOPICS] + [LEGACY_TRUTH]:
        if want.startswith('/'):
            hits = [n for n in names if n == want]
        elif namespace:
            full = f'{_strip(namespace).rstrip("/")}/{want}'.lstrip('/')
            hits = [n for n in names if _strip(n) == full]
        else:
            hits = [n for n in names if _strip(n) == want] or [
                n for n in names if _strip(n).endswith('/' + want)]
        # A bag topic answers one contract name, the first that claims it (the old name
        # ``disturbance_true`` comes last: ``/plant/disturbance_true`` is the rows').
        hits = [n for n in hits if n not in out.values()]
        if len(hits) > 1:
            raise AnalysisError(f'topic {want!r} matches several topics of the bag '
                                f'({", ".join(sorted(hits))}); choose one with --namespace')
        if hits:
            out[want] = hits[0]
    return out


def _parameters(record: Mapping[str, str] | None) -> dict[str, Any]:
    """JSON-decoded values of a ``parameters/<node>`` metadata record."""
    out: dict[str, Any] = {}
    for key, text in (record or {}).items():
        try:
            out[key] = json.loads(text)
        except (TypeError, ValueError):
            out[key] = text
    return out


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def match_nearest(reference_ns: np.ndarray, other_ns: np.ndarray, tolerance_ns: int
                  ) -> np.ndarray:
    """
    Index into sorted ``other_ns`` of the time nearest each reference time, or -1.

    A match must lie within ``tolerance_ns``; ties go to the earlier message.
    """
    ref = np.asarray(reference_ns, np.int64)
    other = np.asarray(other_ns, np.int64)
    if other.size == 0:
        return np.full(ref.size, -1)
    right = np.clip(np.searchsorted(other, ref), 0, other.size - 1)
    left = np.clip(right - 1, 0, other.size - 1)
    use_left = np.abs(ref - other[left]) <= np.abs(other[right] - ref)
    best = np.where(use_left, left, right)
    return np.where(np.abs(other[best] - ref) <= tolerance_ns, best, -1)


def _seconds(ns: np.ndarray, origin: int) -> np.ndarray:
    return (np.asarray(ns, np.int64) - origin) * 1e-9


def node_record(records: Mapping[str, Mapping[str, str]], node: str,
                namespace: str | None = None) -> tuple[str | None, dict[str, Any]]:
    """
    Find the ``parameters/<node>`` metadata record of a graph node and decode its values.

    fj-simulate writes ``parameters/controller``; the recorder writes the node's fully
    qualified name without the leading slash (``parameters/robot1/controller`` in a
    namespace). With ``namespace`` only that namespace's record matches; without, the exact
    name, else the one record ending in ``/<node>``.

    Returns
    -------
    tuple
        ``(record name or None, {parameter: value})``.

    """
    if namespace and _strip(namespace).rstrip('/'):
        names = [f'parameters/{_strip(namespace).rstrip("/")}/{node}']
    else:
        names = [f'parameters/{node}']
        if names[0] not in records:
            names = [n for n in records
                     if n.startswith('parameters/') and n.endswith(f'/{node}')]
    hits = [n for n in names if n in records]
    if len(hits) != 1:
        return None, {}
    return hits[0], _parameters(records[hits[0]])


def _settings(records: Mapping[str, Mapping[str, str]], overrides: Mapping[str, float | None],
              notes: list[str], namespace: str | None = None) -> dict[str, Any]:
    record, controller = node_record(records, 'controller', namespace)
    record = record or CONTROLLER_RECORD
    plant_record, plant = node_record(records, 'plant', namespace)
    out: dict[str, Any] = {}

    t1 = overrides.get('settling_time')
    source = 'option'
    if t1 is None:
        t1 = _number(controller.get('performance.settling_time'))
        source = f'{record} performance.settling_time'
    if t1 is None:
        t1, source = DEFAULT_SETTLING_TIME, 'default'
        notes.append(f'T1 = {DEFAULT_SETTLING_TIME} s assumed: the bag has no '
                     f'{record} performance.settling_time (give --settling-time)')
    out['settling_time'], out['settling_time_source'] = float(t1), source

    limit = overrides.get('torque_limit')
    source = 'option'
    if limit is None:
        limit = _number(controller.get('torque_limit'))
        source = f'{record} torque_limit'
        plant_limit = _number(plant.get('torque_limit'))
        if plant_limit and plant_limit > 0 and (limit is None or plant_limit < limit):
            limit, source = plant_limit, f'{plant_record} torque_limit'
            notes.append("the plant torque limit is below the controller's: saturation is "
                         "counted against the plant's")
    if limit is None:
        source = None
        notes.append('torque limit unknown (no torque_limit parameter in the bag, give '
                     '--torque-limit): no saturation time')
    out['torque_limit'], out['torque_limit_source'] = limit, source

    rate = overrides.get('rate_hz')
    source = 'option'
    if rate is None:
        rate = _number(controller.get('rate_hz'))
        source = f'{record} rate_hz'
    if rate is None:
        for name, values in records.items():
            if name.startswith('parameters/'):
                rate = _number(_parameters(values).get('rate_hz'))
                if rate is not None:
                    source = f'{name} rate_hz'
                    break
    out['rate_hz'], out['rate_source'] = rate, source if rate is not None else None

    link = controller.get('link_joint')
    motor = controller.get('motor_joint')
    out['joints'] = (link if isinstance(link, str) else DEFAULT_JOINTS[0],
                     motor if isinstance(motor, str) else DEFAULT_JOINTS[1])
    return out


def analyze_bag(path: Path | str, *, label: str | None = None, namespace: str | None = None,
                settling_time: float | None = None, torque_limit: float | None = None,
                rate_hz: float | None = None,
                progress: Callable[[int, int], None] | None = None,
                fast: bool = True) -> BagAnalysis:
    """
    Analyse one bag.

    Parameters
    ----------
    path
        Bag directory or bare ``.mcap`` file.
    label
        Name in the reports; default :func:`default_label`.
    namespace
        Namespace of the node graph's topics when the bag holds several.
    settling_time, torque_limit, rate_hz
        Override T1 (s), the torque limit (N m) and the control rate (Hz) of the bag's
        parameter metadata.
    progress
        ``progress(done, total)`` while the messages are read.
    fast
        Read through the chunk indexes (see :mod:`fj_control.tools.analyze.load`).

    Returns
    -------
    BagAnalysis
        ``results``: ``metrics`` (the keys of ``fj-simulate --metrics``),
        ``prescribed_performance``, ``effort``, ``loop_health``, ``settings``, ``notes`` ...;
        ``series``: the plotted arrays (``time``, ``error``, ``bound``, ``torque``;
        ``state_time``, ``link_position``, ``motor_position``; ``reference_time``,
        ``reference``; ``estimate_time``, ``estimate``; ``truth_time``, ``truth``;
        ``periods`` and ``latency`` in s).

    Raises
    ------
    BagError
        If the bag cannot be read (missing, foreign, truncated, corrupt, undecodable).
    AnalysisError
        If it lacks the needed topics or samples.

    """
    path = Path(path)
    notes: list[str] = []
    with open_bag(path) as reader:
        summary = reader.summary()
        records = {m.name: m.data for m in reader.metadata()}
        topics = resolve_topics(summary.topics, namespace)
        _check_required(path, summary, topics)
        signal_topics = [topics[n] for n in SIGNAL_TOPICS + TELEMETRY_TOPICS if n in topics]
        others = [t for t in summary.topics if t not in signal_topics]
        raw = read_topics(reader, signal_topics + others, times_only=others,
                          progress=progress, fast=fast)
    settings = _settings(records, {'settling_time': settling_time,
                                   'torque_limit': torque_limit, 'rate_hz': rate_hz}, notes,
                         namespace)
    fj_record = records.get('fj', {})
    clock_mode = fj_record.get('clock_mode')
    results, series = _analyze(raw, topics, summary, settings, notes, clock_mode)
    results.update(telemetry(raw, topics, records, settings['rate_hz'], clock_mode, notes,
                             namespace))
    results = {
        'label': label or default_label(path),
        'bag': str(path),
        'mcap_file': str(summary.path),
        'source': fj_record.get('source'),
        'clock_mode': fj_record.get('clock_mode'),
        'params_files': _parameters(fj_record).get('params_files'),
        'start_ns': summary.start_ns,
        'end_ns': summary.end_ns,
        'message_count': summary.message_count,
        'topics': {n: topics[n] for n in SIGNAL_TOPICS if n in topics},
        'time_base': results.pop('time_base'),
        'settings': {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
        **results,
        'notes': notes,
    }
    return BagAnalysis(results['label'], path, results, series)


def _check_required(path: Path, summary: BagSummary, topics: Mapping[str, str]) -> None:
    def has(name: str) -> bool:
        return name in topics and summary.topics[topics[name]].message_count > 0

    if has(PERFORMANCE_TOPIC) and has('torque_command'):
        return
    need = ('torque_command',) if has(PERFORMANCE_TOPIC) else REQUIRED
    missing = [n for n in need if not has(n)]
    if missing:
        have = ', '.join(sorted(summary.topics)) or 'none'
        steps = '' if has(PERFORMANCE_TOPIC) else f'{PERFORMANCE_TOPIC} or '
        raise MissingTopicsError(
            f'{path} lacks {steps}the topic{"s" if len(missing) > 1 else ""} '
            f'{", ".join(missing)} (or has no messages on '
            f'{"them" if len(missing) > 1 else "it"}), needed for the metrics; its topics: '
            f'{have}')


def _analyze(raw: Mapping[str, RawTopic], topics: Mapping[str, str], summary: BagSummary,
             settings: dict[str, Any], notes: list[str], clock_mode: str | None = None
             ) -> tuple[dict[str, Any], dict[str, Any]]:
    perf = topics.get(PERFORMANCE_TOPIC)
    if perf is not None and raw[perf].count:
        steps = _batched_steps(raw[perf], settings, notes)
    else:
        steps = _per_step_steps(raw, topics, settings, notes, clock_mode)
    time, error, bound, torque = steps.time, steps.error, steps.bound, steps.torque
    t0 = steps.t0
    rate = settings['rate_hz']
    period_ns = int(round(1e9 / rate))
    t1 = settings['settling_time']
    metrics = compute_metrics(time, error, bound, torque, t1)

    series: dict[str, Any] = {'time': time, 'error': error, 'bound': bound, 'torque': torque,
                              'settling_time': t1, 'torque_limit': settings['torque_limit']}
    link, motor = settings['joints']
    states: JointStates | None = None
    if 'joint_states' in topics and raw[topics['joint_states']].count:
        js_raw = raw[topics['joint_states']]
        states = decode_joint_states(js_raw, (link, motor))
        if states.positional:
            notes.append(f'joint_states names neither {link} nor {motor}: columns 0 and 1 '
                         'taken as link and motor')
        series.update(state_time=_seconds(js_raw.log_ns, t0),
                      link_position=states.position[:, 0],
                      motor_position=states.position[:, 1])
    else:
        notes.append('no joint_states: no y, theta plots and no state-to-command latency')
    if 'reference' in topics and raw[topics['reference']].count:
        ref_raw = raw[topics['reference']]
        reference = decode_joint_states(ref_raw, (link,))
        series.update(reference_time=_seconds(ref_raw.log_ns, t0),
                      reference=reference.position[:, 0])
    else:
        notes.append('no reference: no y_d plot')
    metrics.update(_estimator(raw, topics, states, steps, t1, (link, motor), series, notes))

    results: dict[str, Any] = {'metrics': metrics, 'time_base': steps.time_base}
    outside = ~(np.abs(error) < bound)
    margin = bound - np.abs(error)
    hold = hold_durations(time)
    results['prescribed_performance'] = {
        'bound_held': metrics['bound_held'],
        'first_bound_exit_time': metrics['first_bound_exit_time'],
        'min_bound_margin': metrics['min_bound_margin'],
        'min_bound_margin_time': float(time[int(np.nanargmin(margin))])
        if np.isfinite(margin).any() else None,
        'bound_violation_samples': metrics['bound_violation_samples'],
        'bound_violation_time': float(np.sum(hold[outside])),
        'samples': int(time.size),
        'unpaired_samples': steps.unpaired,
        'final_bound': float(bound[-1]),
    }
    results['effort'] = {'max_abs_torque': metrics['max_abs_torque'],
                         'rms_torque': metrics['rms_torque'],
                         **saturation_metrics(time, torque, settings['torque_limit'])}
    if steps.widened is not None:
        results['widening'] = widening_metrics(time, error, bound, steps.widened)
        series['widened_bound'] = steps.widened
    health, timing = _loop_health(raw, topics, summary, period_ns, rate)
    results['loop_health'] = health
    series.update(timing)
    return _clean(results), series


@dataclass(frozen=True)
class _Steps:
    """The controller's steps of a bag, on the bag's time base (t = 0 at its first output)."""

    t0: int  # ns: log time (per-step topics) or joint-state stamp (batches) of t = 0
    time: np.ndarray
    error: np.ndarray
    bound: np.ndarray
    torque: np.ndarray
    widened: np.ndarray | None
    unpaired: int
    #: Stamp of the joint state the first output answered, when the bag says (batches).
    first_stamp_ns: int | None = None
    time_base: str = TIME_BASE


def _control_period_ns(settings: dict[str, Any], times_ns: np.ndarray, source: str,
                       notes: list[str]) -> int:
    """Return the control period in ns: the bag's rate_hz, else ``times_ns``'s median step."""
    rate = settings['rate_hz']
    if rate is None or not rate > 0:
        median = float(np.median(np.diff(times_ns))) if times_ns.size > 1 else 1e6
        rate = 1e9 / median if median > 0 else 1000.0
        settings['rate_hz'], settings['rate_source'] = rate, f'median {source} period'
        notes.append(f'control rate not in the bag: {rate:.6g} Hz from the median '
                     f'{source} period')
    return int(round(1e9 / rate))


def _batched_steps(raw: RawTopic, settings: dict[str, Any], notes: list[str]) -> _Steps:
    """Read the steps from the controller's performance batches (a row per step, stamped)."""
    batches = decode_timing(raw)
    missing = [c for c in PERFORMANCE_COLUMNS if c not in batches.columns]
    if missing:
        raise AnalysisError(f'{raw.name}: the performance rows lack the column'
                            f'{"s" if len(missing) > 1 else ""} {", ".join(missing)} (columns: '
                            f'{", ".join(batches.columns) or "none"})')
    if batches.skipped:
        notes.append(f'{raw.name}: {batches.skipped} batches with other columns or '
                     'inconsistent sizes left out')
    stamp = batches.column('stamp')
    error, bound = batches.column('error'), batches.column('bound')
    ok = np.isfinite(stamp) & np.isfinite(error) & np.isfinite(bound)
    if not ok.any():
        raise AnalysisError(f'{raw.name}: no row has a finite stamp, error and bound')
    if not ok.all():
        notes.append(f'{int(np.count_nonzero(~ok))} performance rows without a finite error '
                     'or bound were left out')
    stamp_ns = np.round(stamp[ok] * 1e9).astype(np.int64)
    _control_period_ns(settings, stamp_ns, 'performance row', notes)
    t0 = int(stamp_ns[0])
    bound = bound[ok]
    widened = batches.column('widened_bound')[ok]
    return _Steps(t0=t0, time=_seconds(stamp_ns, t0), error=error[ok], bound=bound,
                  torque=batches.column('torque')[ok],
                  widened=np.where(np.isfinite(widened), widened, bound),
                  unpaired=int(np.count_nonzero(~ok)), first_stamp_ns=t0,
                  time_base=TIME_BASE_BATCHED)


def _per_step_steps(raw: Mapping[str, RawTopic], topics: Mapping[str, str],
                    settings: dict[str, Any], notes: list[str], clock_mode: str | None
                    ) -> _Steps:
    """
    Read the steps from the per-step Float64 topics (``telemetry: per_step``, old bags).

    tracking_error, performance_bound and torque_command, one sample each per controller
    period, paired by nearest log time within half a period (lockstep: by order).
    """
    te_raw = raw[topics['tracking_error']]
    rho_raw = raw[topics['performance_bound']]
    tau_raw = raw[topics['torque_command']]
    period_ns = _control_period_ns(settings, te_raw.log_ns, 'tracking_error', notes)
    t0 = int(te_raw.log_ns[0])
    error = decode_float64(te_raw)
    n = te_raw.count
    on_grid = False
    if clock_mode == 'lockstep' and n == rho_raw.count == tau_raw.count:
        # Lockstep: one message of each per step, in publication order; their log times
        # (the /clock in force at reception) can be a step off, so pair by index, and take
        # the step grid as time when there was one /clock per sample, evenly spaced (no
        # repeated or skipped steps).
        i_rho = i_tau = np.arange(n)
        clock = raw.get(topics.get('/clock', ''))
        on_grid = (clock is not None and clock.count == n
                   and bool(np.all(np.diff(clock.log_ns) == period_ns)))
    else:
        i_rho = match_nearest(te_raw.log_ns, rho_raw.log_ns, period_ns // 2)
        i_tau = match_nearest(te_raw.log_ns, tau_raw.log_ns, period_ns // 2)
    paired = (i_rho >= 0) & (i_tau >= 0)
    if not paired.any():
        raise AnalysisError('no tracking_error message has a performance_bound and a '
                            'torque_command within half a control period of it')
    if not paired.all():
        notes.append(f'{int(np.count_nonzero(~paired))} tracking_error samples have no '
                     'performance_bound or torque_command within half a period and were '
                     'left out')
    time = (np.arange(n) * period_ns * 1e-9 if on_grid
            else _seconds(te_raw.log_ns[paired], t0))
    if clock_mode == 'lockstep':
        notes.append('lockstep: tracking_error, performance_bound and torque_command paired '
                     'by order' + (', t on the step grid' if on_grid else '')
                     if n == rho_raw.count == tau_raw.count else
                     'lockstep: tracking_error, performance_bound and torque_command counts '
                     'differ; paired by nearest log time')
    bound = decode_float64(rho_raw)[i_rho[paired]]
    widened = None
    if 'widened_bound' in topics and raw[topics['widened_bound']].count:
        # The saturation-aware bound (core.saturation), published with tracking_error.
        w_raw = raw[topics['widened_bound']]
        i_w = match_nearest(te_raw.log_ns[paired], w_raw.log_ns, period_ns // 2)
        widened = np.where(i_w >= 0, decode_float64(w_raw)[np.maximum(i_w, 0)], bound)
    return _Steps(t0=t0, time=time, error=error[paired], bound=bound,
                  torque=decode_float64(tau_raw)[i_tau[paired]], widened=widened,
                  unpaired=int(np.count_nonzero(~paired)))


def _truth(raw: Mapping[str, RawTopic], topics: Mapping[str, str], joints: tuple[str, str]
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """Return the true disturbances ``(stamp ns, (n, 2) delta1, delta2)``, or None."""
    if DISTURBANCE_TRUE_TOPIC in topics and raw[topics[DISTURBANCE_TRUE_TOPIC]].count:
        rows = decode_timing(raw[topics[DISTURBANCE_TRUE_TOPIC]])
        stamp = rows.column('stamp')
        ok = np.isfinite(stamp)
        return (np.round(stamp[ok] * 1e9).astype(np.int64),
                np.column_stack([rows.column('link')[ok], rows.column('motor')[ok]]))
    if LEGACY_TRUTH in topics and raw[topics[LEGACY_TRUTH]].count:
        truth = decode_joint_states(raw[topics[LEGACY_TRUTH]], joints)
        order = np.argsort(truth.stamp_ns, kind='stable')
        return truth.stamp_ns[order], truth.effort[order]
    return None


def _estimator(raw: Mapping[str, RawTopic], topics: Mapping[str, str],
               states: JointStates | None, steps: _Steps, t1: float,
               joints: tuple[str, str], series: dict[str, Any], notes: list[str]
               ) -> dict[str, Any]:
    t0 = steps.t0
    if 'disturbance_estimate' not in topics or not raw[topics['disturbance_estimate']].count:
        notes.append('no disturbance_estimate: no estimator plot or errors')
        return {}
    est_raw = raw[topics['disturbance_estimate']]
    estimate = decode_joint_states(est_raw, joints)
    series.update(estimate_time=_seconds(est_raw.log_ns, t0), estimate=estimate.effort)
    truth = _truth(raw, topics, joints)
    if truth is None:
        notes.append('no disturbance_true (a recording of real hardware has none): no '
                     'estimator errors')
        return {}
    truth_ns, truth_effort = truth
    series.update(truth_time=_seconds(truth_ns, t0), truth=truth_effort)
    # Paired by stamp: both carry the stamp of the joint state they belong to (the rows as
    # float64 seconds, within 1 us of it; samples are a period apart).
    stamps, i_est = np.unique(estimate.stamp_ns, return_index=True)
    i_true = match_nearest(stamps, truth_ns, STAMP_TOLERANCE_NS)
    found = i_true >= 0
    common, i_est, i_true = stamps[found], i_est[found], i_true[found]
    if common.size == 0:
        notes.append('disturbance_estimate and disturbance_true share no header stamp: no '
                     'estimator errors')
        return {}
    unmatched = est_raw.count - common.size
    if unmatched:
        notes.append(f'{unmatched} disturbance_estimate messages have no disturbance_true '
                     'with the same stamp')
    # Stamp of the state the controller's first output was computed from: t = 0.
    origin = int(estimate.stamp_ns.min())
    if steps.first_stamp_ns is not None:
        origin = steps.first_stamp_ns
    elif states is not None and states.stamp_ns.size:
        js_log = raw[topics['joint_states']].log_ns
        k = int(np.searchsorted(js_log, t0, side='right')) - 1
        origin = int(states.stamp_ns[max(k, 0)])
    time = _seconds(common, origin)
    return estimator_metrics(time, (truth_effort[i_true, 0], truth_effort[i_true, 1]),
                             (estimate.effort[i_est, 0], estimate.effort[i_est, 1]), t1)


def _loop_health(raw: Mapping[str, RawTopic], topics: Mapping[str, str],
                 summary: BagSummary, period_ns: int, rate: float
                 ) -> tuple[dict[str, Any], dict[str, Any]]:
    contract = {bag_name: name for name, bag_name in topics.items()}
    per_topic: dict[str, Any] = {}
    for name, topic in raw.items():
        role = contract.get(name)
        # Batches and status reports come at their own rates: no per-period expectation.
        per_period = role is not None and role not in BATCHED_TOPICS
        stats = interval_statistics(topic.log_ns, period_ns if per_period else None)
        stats['type'] = topic.type_name
        stats['contract_topic'] = role
        if per_period:
            stats['expected'] = expected_message_count(summary.start_ns, summary.end_ns,
                                                       period_ns)
            stats['missing'] = max(stats['expected'] - stats['count'], 0)
        else:
            stats['expected'] = stats['missing'] = None
        per_topic[name] = stats
    absent = {t.name: OPTIONAL.get(t.name, 'expected') for t in TOPICS
              if t.recorded and t.name not in topics}
    health: dict[str, Any] = {
        'nominal_rate_hz': float(rate),
        'nominal_period': period_ns * 1e-9,
        'gap_threshold': 2 * period_ns * 1e-9,
        'recording_duration': summary.duration_ns * 1e-9,
        'topics': per_topic,
        'absent_topics': absent,
    }
    timing: dict[str, Any] = {'periods': {}}
    for name in ('joint_states', 'torque_command'):
        if name in topics and raw[topics[name]].count > 1:
            timing['periods'][name] = np.diff(raw[topics[name]].log_ns) * 1e-9
    if 'joint_states' in topics and raw[topics['joint_states']].count:
        cmd = raw[topics['torque_command']].log_ns
        js = raw[topics['joint_states']].log_ns
        health['state_to_command_latency'] = latency_statistics(cmd, js)
        timing['latency'] = state_latencies(cmd, js)
    else:
        health['state_to_command_latency'] = None
    return health, timing


def _clean(value: Any) -> Any:
    """Non-finite floats to None, numpy scalars to Python, recursively (for JSON)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value



def telemetry(raw: Mapping[str, RawTopic], topics: Mapping[str, str],
              records: Mapping[str, Mapping[str, str]], rate_hz: float | None,
              clock_mode: str | None, notes: list[str], namespace: str | None = None
              ) -> dict[str, Any]:
    """
    Loop timing per node (from ``<node>/loop_timing``) and the last diagnostics per node.

    The nominal period of a node is 1 / its own ``rate_hz`` parameter in the bag, else
    1 / ``rate_hz`` (the analysis' control rate). In lockstep the periods are wall-clock
    time per step while the nominal period is simulated time: no lateness is reported there.

    Returns
    -------
    dict
        ``loop_timing``: node -> ``topic``, ``columns``, ``batches``, ``skipped_batches`` and
        the keys of :func:`fj_control.core.loop_metrics.loop_timing_statistics`;
        ``diagnostics``: status name -> ``level``, ``message``, ``hardware_id``, ``values``
        (of the last status), ``stamp`` (s), ``statuses`` (how many), ``worst_level``.

    """
    timing: dict[str, Any] = {}
    for contract in TIMING_TOPICS:
        if contract not in topics or not raw[topics[contract]].count:
            continue
        node = contract.split('/', 1)[0]
        batches = decode_timing(raw[topics[contract]])
        _, params = node_record(records, node, namespace)
        rate = _number(params.get('rate_hz')) or rate_hz
        nominal = 1.0 / rate if rate and clock_mode != 'lockstep' else None
        stats = loop_timing_statistics({c: batches.column(c) for c in batches.columns},
                                       nominal)
        timing[node] = {'topic': topics[contract], 'columns': list(batches.columns),
                        'batches': batches.batches, 'skipped_batches': batches.skipped,
                        **stats}
        if batches.skipped:
            notes.append(f'{topics[contract]}: {batches.skipped} batches with other columns '
                         'or inconsistent sizes left out')
    if not timing:
        notes.append('no loop_timing telemetry (offline bags, and recordings older than the '
                     'telemetry, have none): no per-node loop timing')
    elif clock_mode == 'lockstep':
        notes.append('lockstep: loop_timing periods are wall-clock time per step; no late '
                     'share against the (simulated) nominal period')
    diagnostics: dict[str, Any] = {}
    if DIAGNOSTICS_TOPIC in topics and raw[topics[DIAGNOSTICS_TOPIC]].count:
        for status in decode_diagnostics(raw[topics[DIAGNOSTICS_TOPIC]]):
            entry = diagnostics.setdefault(status.name, {'statuses': 0, 'worst_level': 0})
            entry.update(level=status.level, message=status.message,
                         hardware_id=status.hardware_id, values=status.values,
                         stamp=status.stamp_ns * 1e-9, statuses=entry['statuses'] + 1,
                         worst_level=max(entry['worst_level'], status.level))
    return _clean({'loop_timing': timing, 'diagnostics': diagnostics})
