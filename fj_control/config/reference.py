"""
The parameter reference and the topic table, generated from the schema.

Every ROS parameter a node declares comes from a params dataclass field (:func:`param`
metadata: description, range, choices, read_only) in the node registry
(:data:`fj_control.config.schema.REGISTRY`) or in the node-shell groups
(:func:`fj_control.config.graph.shell_groups`). This module renders them in the vocabulary
of ``generate_parameter_library`` (``type``, ``default_value``, ``description``,
``read_only``, ``validation`` with ``bounds<>``, ``gt<>``, ``gt_eq<>``, ``lt_eq<>``,
``one_of<>``), one Markdown page per node, and the topic contract
(:data:`fj_control.config.topics.TOPICS`) as one table. The committed pages under ``docs/``
are this output (``test/test_docs.py`` keeps them so); regenerate them with::

    python -m fj_control.config.reference docs/

No rclpy here.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
import dataclasses
from pathlib import Path
import sys
import typing
from typing import Any

from fj_control.config.graph import shell_groups
from fj_control.config.schema import LoopParams, node_groups, REGISTRY
from fj_control.config.topics import TIMING_COLUMNS, TIMING_COLUMNS_LOCKSTEP, TOPICS

#: The command that rewrites the generated pages (named in their headers and in test failures).
COMMAND = 'python -m fj_control.config.reference docs/'

#: ROS parameter types of the Python field types, as generate_parameter_library names them.
_TYPES = {float: 'double', int: 'int', bool: 'bool', str: 'string'}


def _type_name(cls: type, field: dataclasses.Field) -> str:
    hint = typing.get_type_hints(cls)[field.name]
    if typing.get_origin(hint) is tuple:
        return f'{_TYPES[typing.get_args(hint)[0]]}_array'
    return _TYPES[hint]


def _literal(value: Any) -> str:
    """Return a value as a YAML flow literal (the form a params file or ``-p`` takes)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_literal(v) for v in value) + ']'
    return repr(value)


def _default(field: dataclasses.Field) -> Any:
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return field.default


def validation(cls: type, field: dataclasses.Field) -> dict[str, list[Any]]:
    """
    Return a field's range and choices as generate_parameter_library validators.

    An inclusive range is ``bounds<>: [low, high]``; an exclusive lower bound (``open_low``)
    is ``gt<>``, an inclusive one alone ``gt_eq<>``, an upper bound alone ``lt_eq<>``;
    choices are ``one_of<>: [[...]]``. Bounds take the field's type (an int field's bounds
    are ints).
    """
    meta = field.metadata
    low, high, choices = meta.get('low'), meta.get('high'), meta.get('choices')
    kind = int if _type_name(cls, field) == 'int' else float
    out: dict[str, list[Any]] = {}
    if low is not None and high is not None and not meta.get('open_low'):
        out['bounds<>'] = [kind(low), kind(high)]
    else:
        if low is not None:
            out['gt<>' if meta.get('open_low') else 'gt_eq<>'] = [kind(low)]
        if high is not None:
            out['lt_eq<>'] = [kind(high)]
    if choices:
        out['one_of<>'] = [list(choices)]
    return out


def _cell(text: str) -> str:
    """Escape what Markdown would read as table syntax, HTML or emphasis."""
    for char in ('\\', '|', '<', '*'):
        text = text.replace(char, '\\' + char)
    return text


def _validation_cell(rules: Mapping[str, list[Any]]) -> str:
    return '; '.join(f'`{name}: {_literal(args)}`' for name, args in rules.items())


def _qualified(cls: type) -> str:
    return f'{cls.__module__}.{cls.__qualname__}'


def _summary(cls: type) -> str:
    # The docstring's first paragraph, its reST literals as Markdown code spans.
    doc = (cls.__doc__ or '').strip()
    return doc.split('\n\n', 1)[0].replace('\n', ' ').replace('``', '`')


def _group_section(title: str, prefix: str, cls: type) -> list[str]:
    where = f'prefix `{prefix}.`' if prefix else 'top-level names'
    lines = [f'## {title}', '', f'`{_qualified(cls)}`, {where}: {_summary(cls)}', '']
    if '__post_init__' in vars(cls):
        lines += [f'Relations between these parameters are checked by '
                  f'`{cls.__qualname__}.__post_init__` (at start-up and on every change).', '']
    lines += ['| name | type | default_value | read_only | validation | description |',
              '|---|---|---|---|---|---|']
    for f in dataclasses.fields(cls):
        name = f'{prefix}.{f.name}' if prefix else f.name
        lines.append(f'| `{name}` | {_type_name(cls, f)} | `{_literal(_default(f))}` | '
                     f'{_literal(bool(f.metadata.get("read_only")))} | '
                     f'{_validation_cell(validation(cls, f))} | '
                     f'{_cell(f.metadata.get("description", ""))} |')
    return lines + ['']


def node_names() -> tuple[str, ...]:
    """Return the nodes that have a parameter page, in registry (start) order."""
    return tuple(REGISTRY)


def node_reference(node: str) -> str:
    """
    Return the Markdown parameter reference of one node of the registry.

    Every ROS parameter the node declares: its schema groups (the loop group first), then its
    node-shell group, each as a table of name, type, default_value, read_only, validation and
    description.

    Raises
    ------
    KeyError
        If ``node`` is not in the registry.

    """
    if node not in REGISTRY:
        raise KeyError(f'no node {node!r} in the registry; nodes: {", ".join(REGISTRY)}')
    lines = [f'# Parameters of the `{node}` node', '',
             f'Generated from the schema by `{COMMAND}`; do not edit. How params files and '
             'overrides work: [parameters.md](../parameters.md).', '',
             'Types and validators are named as in generate_parameter_library. Every double '
             '(and every entry of a double_array) must also be finite, and a double is never '
             'given as an integer (`2.0`, not `2`): rclpy rejects it. A parameter with '
             "`read_only: true` is set at start-up only. The node also has rclpy's own "
             '`use_sim_time`.', '']
    for group, (prefix, cls) in node_groups(node).items():
        title = 'loop (every node, usually under `/**`)' if cls is LoopParams else group
        lines += _group_section(title, prefix, cls)
    for prefix, cls in shell_groups(node).values():
        lines += _group_section('node shell (not read by the offline tools)', prefix,
                                cls)
    lines += ['Relations between groups and nodes (torque limits within `effort_limit`, '
              'timeouts longer than a control period, the initial error inside rho(0)) are '
              'checked by `fj_control.config.graph.check_relations`.', '']
    return '\n'.join(lines)


def topics_reference() -> str:
    """Return the Markdown topic table of the graph's topic contract."""
    lines = ['# Topics', '',
             f'Generated from `fj_control.config.topics.TOPICS` by `{COMMAND}`; do not edit. '
             'The graph around them: [graph.md](graph.md).', '',
             'All names are relative (namespaces and remapping apply), except `/clock` and '
             "`/diagnostics` (global by ROS convention); `<node>/loop_timing` is each node's "
             'private `~/loop_timing`. Units follow REP-103 (rad, rad/s, N m, s). QoS is '
             "the publisher's: volatile, with the reliability and history depth given (a "
             'reliable reader that stalls, a recorder, has up to that many samples repaired; '
             'the commands keep 10, [recording.md](recording.md#a-stalled-recorder)); '
             'free-running, every subscription is best effort (it matches reliable and '
             'best-effort publishers alike), in lockstep every endpoint is reliable and keeps '
             'all; every endpoint takes `qos_overrides` '
             '([deployment.md](deployment.md#qos-over-a-network)).', '',
             '| topic | type | publisher | subscribers | units | QoS | meaning |',
             '|---|---|---|---|---|---|---|']
    for t in TOPICS:
        qos = f'{"reliable" if t.reliable else "best effort"}, keep-last {t.depth}'
        subscribers = ', '.join(t.subscribers) if t.subscribers else '-'
        lines.append(f'| `{t.name}` | {t.type_name} | {_cell(t.publisher)} | '
                     f'{_cell(subscribers)} | {_cell(t.units)} | {qos} | {_cell(t.meaning)} |')
    lines += ['', "Columns of each node's `loop_timing` rows (all in s; free-running):", '']
    for node, columns in TIMING_COLUMNS.items():
        lines.append(f'- `{node}/loop_timing`: {", ".join(columns)}')
    lines += ['', f'In lockstep every node\'s rows are {", ".join(TIMING_COLUMNS_LOCKSTEP)} '
              '(stamps are simulated time, so ages and latency are not measured). `time` is the '
              "system clock when the period's work began (s since the epoch), `period` the "
              'steady-clock time since the previous period, `input_age` `time` minus the stamp '
              'of the input used (the plant: since the command used arrived), `latency` the '
              'joint-state stamp to the torque_command publish.', '']
    return '\n'.join(lines)


def pages() -> dict[str, str]:
    """Return every generated page: path relative to ``docs/`` -> Markdown text."""
    out = {f'parameters/{node}.md': node_reference(node) for node in node_names()}
    out['topics.md'] = topics_reference()
    return out


def main(argv: list[str] | None = None) -> int:
    """Write (or, with ``--check``, compare) the generated pages under a docs directory."""
    p = argparse.ArgumentParser(prog='python -m fj_control.config.reference',
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('docs', type=Path, help='the docs directory (docs/)')
    p.add_argument('--check', action='store_true',
                   help='write nothing; exit 1 if a page differs from the generated text')
    args = p.parse_args(argv)
    stale = []
    for rel, text in pages().items():
        path = args.docs / rel
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
            print(f'wrote {path}')
    if stale:
        print(f'stale: {", ".join(stale)}; run {COMMAND}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
