"""
Print the robustness matrix of the default controller (offline, deterministic).

Each row of fj_control.tools.robustness changes one thing against config/default.yaml (the
actuator's limit, encoders and noise, command delay and jitter, the control rate, the true
I, J, K, disturbance steps, references) and runs the offline loop on y_d = sin 2t and the
0.5 rad step, or on the row's own reference. Before the matrix: the torque each reference
physically needs, and with --sweep the torque-limit sweep from half that need up; with
--margins the sampled-loop analysis (delay margins with exact and derived velocity, 14-bit
noise response, disturbance steps) that the default was chosen on.

Examples
--------
fj-robustness
fj-robustness --margins --sweep --markdown out/robustness.md
fj-robustness --rows nominal '14-bit' 'delay 3 ms' --duration 4

"""

from __future__ import annotations

import argparse
from dataclasses import asdict
import json
import math
from pathlib import Path
import sys

from fj_control.tools.robustness import (
    DURATION,
    margins,
    margins_markdown,
    markdown,
    Row,
    ROWS,
    run_cell,
    run_matrix,
    torque_need,
)


def parser() -> argparse.ArgumentParser:
    """Return the command-line interface of fj-robustness."""
    p = argparse.ArgumentParser(prog='fj-robustness', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--rows', nargs='+', metavar='NAME', help='only these rows (names as '
                   'printed); default all')
    p.add_argument('--duration', type=float, default=DURATION,
                   help=f'simulated time per run, s (default {DURATION:g})')
    p.add_argument('--margins', action='store_true', help='print the sampled-loop analysis')
    p.add_argument('--sweep', action='store_true',
                   help='print the torque-limit sweep on both references')
    p.add_argument('--markdown', type=Path, help='also write everything printed to this file')
    p.add_argument('--json', type=Path, help='write the matrix as JSON')
    return p


def _sweep(duration: float) -> str:
    lines = ['| reference | torque limit | bound held | widened to | max \\|e\\| after T1 '
             '| max \\|q − y_d\\| after T1 | restarts | lock recoveries | diverged |',
             '|---|---|---|---|---|---|---|---|---|']
    for trajectory in ('sine', 'step'):
        need = torque_need(trajectory)[0]
        for factor in (0.5, 1.0, 1.25, 1.5, 2.0):
            limit = factor * need
            r = run_cell(Row(f'{factor:g} x need', '',
                             (f'controller.torque_limit:={limit!r}',)), trajectory, duration)
            widened = '—' if r.widened_peak is None else f'{r.widened_peak:.3g} rad'
            lines.append(f'| {trajectory} | {limit:.1f} N·m ({factor:g} x need) | '
                         f'{"yes" if r.bound_held else "**no**"} | {widened} '
                         f'| {r.max_error_after_t1:.2e} rad '
                         f'| {r.max_user_error_after_t1:.2e} rad | {r.restarts} '
                         f'| {r.lock_recoveries} | {"**yes**" if r.diverged else "no"} |')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the matrix and print it."""
    args = parser().parse_args(argv)
    rows = ROWS
    if args.rows:
        known = {r.name: r for r in ROWS}
        unknown = [n for n in args.rows if n not in known]
        if unknown:
            print(f'fj-robustness: unknown rows {unknown}; rows: {", ".join(known)}',
                  file=sys.stderr)
            return 2
        rows = tuple(known[n] for n in args.rows)
    out: list[str] = []

    def emit(text: str = '') -> None:
        print(text, flush=True)
        out.append(text)

    sine, step = torque_need('sine'), torque_need('step')
    emit('Torque the reference physically needs (inverse dynamics of the Section 5 plant '
         'along the reference the law tracks, + Coulomb friction and disturbance bounds):')
    emit(f'- sin 2t from rest: {sine[0]:.2f} N·m (the blend into y_d by T1), '
         f'{sine[1]:.2f} N·m from 1 s on')
    emit(f'- 0.5 rad step from rest: {step[0]:.2f} N·m, {step[1]:.2f} N·m from 1 s on')
    emit()
    if args.margins:
        emit('Sampled-loop analysis (fj_control.sim.margins), frozen bound:')
        emit()
        emit(margins_markdown(margins()))
        emit()
    if args.sweep:
        emit('Torque-limit sweep:')
        emit()
        emit(_sweep(args.duration))
        emit()
    results = run_matrix(rows, args.duration)
    emit(f'Robustness matrix ({args.duration:g} s per run):')
    emit()
    emit(markdown(results))
    goal = {r.name for r in rows if r.bound_goal}
    lost = [f'{r.row} / {r.trajectory}' for r in results
            if r.row in goal and not r.bound_held]
    diverged = [f'{r.row} / {r.trajectory}' for r in results if r.diverged]
    emit()
    emit(f'Bound lost where it is the goal: {", ".join(lost) or "none"}. '
         f'Diverged: {", ".join(diverged) or "none"}.')
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text('\n'.join(out) + '\n')
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(
            [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
              for k, v in asdict(r).items() if k != 'metrics'} for r in results], indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
