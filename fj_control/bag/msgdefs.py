"""
Message definitions for MCAP schemas, read from the installed ``.msg`` files.

rosbag2 (Jazzy) stores, for each message type, the type's own ``.msg`` text followed by each
dependency once, depth first, dependencies of one file in sorted order; each dependency is
a newline, a line of 80 ``=``, a line ``MSG: dep_pkg/DepType`` and that type's ``.msg`` text::

    <text of pkg/msg/Type.msg>

    ================================================================================
    MSG: dep_pkg/DepType
    <text of dep_pkg/msg/DepType.msg>
    ...

(``rosbag2_cpp`` ``LocalMessageDefinitionSource::get_full_text``). This module builds exactly
that text from the ``.msg`` files under ``<prefix>/share/<pkg>/msg/``, searching every prefix
of ``AMENT_PREFIX_PATH`` and then ``sys.prefix``. Definitions are never written by hand here:
a wrong ``Header`` silently breaks decoding everywhere.

The RIHS01 type hash that Jazzy records as ``type_description_hash`` is read from the
``<Type>.json`` file that rosidl installs beside the ``.msg`` file; it is an empty string when
that file is missing (rosbag2 accepts an empty hash).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
import functools
import json
import os
from pathlib import Path
import re
import sys

from fj_control.bag.errors import MessageDefinitionError, MessageDefinitionNotFoundError

#: Field types that are not messages (``.msg`` primitives, bounded strings reduced to these).
PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring',
})

#: Schema encoding of the text built here (MCAP registry, rosbag2).
SCHEMA_ENCODING = 'ros2msg'

SEPARATOR = '=' * 80

_NAME = r'[A-Za-z][A-Za-z0-9_]*'
_TYPE_NAME_RE = re.compile(rf'^({_NAME})/(?:(msg)/)?({_NAME})$')
_FIELD_TYPE_RE = re.compile(rf'^{_NAME}(?:/{_NAME}){{0,2}}$')
_MAX_DEPTH = 50


@dataclass(frozen=True)
class MessageDefinition:
    """
    The schema of one message type as a rosbag2 MCAP file stores it.

    Attributes
    ----------
    name
        Full type name, ``pkg/msg/Type``: the MCAP schema name.
    text
        Full ``ros2msg`` definition, dependencies included.
    type_hash
        ``RIHS01_...`` hash from the installed ``.json`` file, or ``''`` if there is none.
    encoding
        Schema encoding, always ``ros2msg``.

    """

    name: str
    text: str
    type_hash: str
    encoding: str = SCHEMA_ENCODING


def normalize_type_name(type_name: str) -> str:
    """
    Return the full ``pkg/msg/Type`` form of ``pkg/msg/Type`` or ``pkg/Type``.

    Raises
    ------
    MessageDefinitionError
        If the name has neither form (e.g. no package, or a service type).

    """
    match = _TYPE_NAME_RE.match(type_name)
    if match is None:
        raise MessageDefinitionError(
            f'message type name {type_name!r} is not of the form pkg/msg/Type or pkg/Type')
    pkg, _, name = match.groups()
    return f'{pkg}/msg/{name}'


def search_prefixes() -> tuple[Path, ...]:
    """
    Return the install prefixes searched for ``share/<pkg>/msg``, in search order.

    Every entry of ``AMENT_PREFIX_PATH`` (overlays first, as ament resolves packages), then
    ``sys.prefix`` (the virtualenv, where the ROS message wheels install their ``share``).
    """
    prefixes: list[Path] = []
    for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if entry:
            prefixes.append(Path(entry))
    prefixes.append(Path(sys.prefix))
    unique: list[Path] = []
    for prefix in prefixes:
        if prefix not in unique:
            unique.append(prefix)
    return tuple(unique)


def find_msg_file(type_name: str, prefixes: Sequence[Path | str] | None = None) -> Path:
    """
    Locate the ``.msg`` file of a message type.

    Parameters
    ----------
    type_name
        ``pkg/msg/Type`` or ``pkg/Type``.
    prefixes
        Install prefixes to search; default :func:`search_prefixes`.

    Raises
    ------
    MessageDefinitionNotFoundError
        Naming the type and every path that was tried.

    """
    full = normalize_type_name(type_name)
    return _find(full, _prefix_tuple(prefixes), needed_by=())


def message_definition(type_name: str,
                       prefixes: Sequence[Path | str] | None = None) -> MessageDefinition:
    """
    Build (once, then from a cache) the full rosbag2 schema of a message type.

    Parameters
    ----------
    type_name
        ``pkg/msg/Type`` or ``pkg/Type``, e.g. ``sensor_msgs/msg/JointState``.
    prefixes
        Install prefixes to search; default :func:`search_prefixes` at call time.

    Returns
    -------
    MessageDefinition
        Name, ``ros2msg`` text with every dependency once, and the RIHS01 hash.

    Raises
    ------
    MessageDefinitionNotFoundError
        If the type or one of its dependencies has no ``.msg`` file in the searched paths.
    MessageDefinitionError
        If a ``.msg`` file has a field type that cannot be parsed.

    """
    return _definition(normalize_type_name(type_name), _prefix_tuple(prefixes))


def schema_text(type_name: str, prefixes: Sequence[Path | str] | None = None) -> str:
    """Return the full ``ros2msg`` schema text of a type (see :func:`message_definition`)."""
    return message_definition(type_name, prefixes).text


def type_hash(type_name: str, prefixes: Sequence[Path | str] | None = None) -> str:
    """Return the RIHS01 type hash of a type, or ``''`` if no ``.json`` file records it."""
    return message_definition(type_name, prefixes).type_hash


def msg_dependencies(text: str, package: str) -> list[str]:
    """
    List the message types a ``.msg`` text refers to, as ``pkg/Type``, sorted, each once.

    Comments, blank lines, constants and primitive (also bounded and array) fields are
    skipped; a bare ``Header`` is ``std_msgs/Header``; any other bare type is in ``package``.

    Raises
    ------
    MessageDefinitionError
        If a field type is not a valid ROS type name.

    """
    deps: set[str] = set()
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith('#'):
            continue
        token = line.split(None, 1)[0]
        base = token.split('[', 1)[0].split('<=', 1)[0]
        if base in PRIMITIVE_TYPES:
            continue
        if not _FIELD_TYPE_RE.match(base):
            raise MessageDefinitionError(
                f'line {number} of a {package} definition: cannot parse field type {token!r}')
        parts = base.split('/')
        if len(parts) == 1:
            deps.add('std_msgs/Header' if base == 'Header' else f'{package}/{base}')
        elif len(parts) == 2:
            deps.add(base)
        elif parts[1] == 'msg':
            deps.add(f'{parts[0]}/{parts[2]}')
        else:
            raise MessageDefinitionError(
                f'line {number} of a {package} definition: field type {token!r} is not a '
                'message type')
    return sorted(deps)


def clear_cache() -> None:
    """Forget every cached definition (e.g. after installing message packages)."""
    _definition.cache_clear()
    _read_msg.cache_clear()


def _prefix_tuple(prefixes: Sequence[Path | str] | None) -> tuple[Path, ...]:
    if prefixes is None:
        return search_prefixes()
    return tuple(Path(p) for p in prefixes)


def _candidates(full: str, prefixes: Iterable[Path]) -> list[Path]:
    pkg, _, name = full.split('/')
    return [prefix / 'share' / pkg / 'msg' / f'{name}.msg' for prefix in prefixes]


def _find(full: str, prefixes: tuple[Path, ...], needed_by: tuple[str, ...]) -> Path:
    candidates = _candidates(full, prefixes)
    for path in candidates:
        if path.is_file():
            return path
    chain = f' (needed by {" <- ".join(reversed(needed_by))})' if needed_by else ''
    tried = '\n  '.join(str(p) for p in candidates) or '(no prefixes)'
    raise MessageDefinitionNotFoundError(
        f'no .msg definition for {full}{chain}; searched:\n  {tried}\n'
        'Install the message package (a ROS 2 Jazzy install on AMENT_PREFIX_PATH, or its '
        'wheels in this Python environment).')


@functools.cache
def _read_msg(full: str, prefixes: tuple[Path, ...],
              needed_by: tuple[str, ...]) -> tuple[str, Path]:
    path = _find(full, prefixes, needed_by)
    return path.read_text(encoding='utf-8'), path


@functools.cache
def _definition(full: str, prefixes: tuple[Path, ...]) -> MessageDefinition:
    seen: set[str] = {_short(full)}

    def append(current: str, chain: tuple[str, ...]) -> str:
        if len(chain) > _MAX_DEPTH:
            raise MessageDefinitionError(
                f'definition of {full} nests deeper than {_MAX_DEPTH} levels')
        text, _ = _read_msg(current, prefixes, chain)
        parts = [text]
        for dep in msg_dependencies(text, current.split('/', 1)[0]):
            if dep in seen:
                continue
            seen.add(dep)
            parts.append(f'\n{SEPARATOR}\nMSG: {dep}\n')
            parts.append(append(_full(dep), chain + (current,)))
        return ''.join(parts)

    text = append(full, ())
    _, path = _read_msg(full, prefixes, ())
    return MessageDefinition(name=full, text=text, type_hash=_hash_from_json(full, path))


def _short(full: str) -> str:
    pkg, _, name = full.split('/')
    return f'{pkg}/{name}'


def _full(short: str) -> str:
    pkg, name = short.split('/')
    return f'{pkg}/msg/{name}'


def _hash_from_json(full: str, msg_path: Path) -> str:
    json_path = msg_path.with_suffix('.json')
    try:
        doc = json.loads(json_path.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return ''
    for entry in doc.get('type_hashes', ()):
        if isinstance(entry, dict) and entry.get('type_name') == full:
            value = entry.get('hash_string', '')
            return value if isinstance(value, str) and value.startswith('RIHS01_') else ''
    return ''
