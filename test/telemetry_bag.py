"""
Synthetic telemetry for tests: loop_timing batches and /diagnostics as plain messages.

The messages follow the topic contract (:mod:`fj_control.config.topics`): a loop_timing batch is a
Float64MultiArray with ``dim[0]`` = ('sample', rows) and ``dim[1]`` = (comma-joined column
names, columns), data row-major; a diagnostics message is a DiagnosticArray with one status
per node. They are written with our own bag writer, so analyser tests need no node graph.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fj_control.config.topics import row_batch, stamp


def loop_timing(rows: np.ndarray, columns: Sequence[str]) -> dict:
    """std_msgs/Float64MultiArray of one batch (``rows``: shape (n, len(columns)))."""
    rows = np.asarray(rows, dtype=float).reshape(-1, len(columns))
    return row_batch(rows.tolist(), tuple(columns))


def diagnostics(ns: int, statuses: Sequence[tuple[int, str, str, Mapping[str, str]]]) -> dict:
    """diagnostic_msgs/DiagnosticArray: ``(level, name, message, {key: value})`` per status."""
    return {'header': {'stamp': stamp(ns), 'frame_id': ''},
            'status': [{'level': level, 'name': name, 'message': message, 'hardware_id': '',
                        'values': [{'key': k, 'value': v} for k, v in values.items()]}
                       for level, name, message, values in statuses]}
