"""
The documentation agrees with the code, and its measured numbers with the simulation.

- The generated pages (``docs/parameters/<node>.md``, ``docs/topics.md``) equal what
  :mod:`fj_control.config.reference` generates now, and that generator lists every declared
  parameter with validators that mean what the field checks do.
- The README stays a front door (at most 10 KB), names the two commands CI relies on, and
  every relative link in it and in ``docs/`` resolves (anchors included).
- Every ``NODE.PARAM:=VALUE`` example in the README, the docs' code and the command-line
  help texts passes the graph's parameter check.
- The exit times of the paper's parameter set and the smallest torque limits of the default
  stated in ``docs/method.md`` are what the offline loop gives.
"""

import ast
import dataclasses
from pathlib import Path
import re

import numpy as np
import pytest

from fj_control.config import reference
from fj_control.config.graph import check_params, shell_groups
from fj_control.config.schema import closed_loop, declared_names, node_groups
from fj_control.config.topics import TOPICS
from fj_control.core.metrics import run_metrics
from fj_control.core.params import check_field, ParamsError

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / 'docs'
CONFIG = ROOT / 'config'
README = ROOT / 'README.md'

#: The README's hard size limit, bytes (10 KB read as 10,000, the stricter reading).
README_LIMIT = 10_000


def _markdown_files() -> list[Path]:
    return [README, *sorted(DOCS.rglob('*.md'))]


# --- generated pages -----------------------------------------------------------------------

@pytest.mark.parametrize('rel', sorted(reference.pages()))
def test_generated_page_is_current(rel):
    path = DOCS / rel
    want = reference.pages()[rel]
    assert path.is_file(), f'{path} is missing: run {reference.COMMAND}'
    assert path.read_text() == want, f'{path} is stale: run {reference.COMMAND}'


def _page_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        m = re.match(r'^\| `([^`]+)` \| (.*) \|$', line)
        if m:
            rows[m.group(1)] = [c.strip() for c in re.split(r'(?<!\\)\|', m.group(2))]
    return rows


@pytest.mark.parametrize('node', reference.node_names())
def test_parameter_page_lists_every_declared_parameter(node):
    # The node declares its schema groups and its shell group (ros.parameters does the same
    # union); the page must list exactly those names, with the type the field has.
    want = set(declared_names(node))
    for prefix, cls in shell_groups(node).values():
        want |= {f'{prefix}.{f.name}' if prefix else f.name for f in dataclasses.fields(cls)}
    rows = _page_rows(reference.node_reference(node))
    assert set(rows) == want
    kinds = {'double': float, 'int': int, 'bool': bool, 'string': str}
    groups = {**node_groups(node), **shell_groups(node)}
    for prefix, cls in groups.values():
        for f in dataclasses.fields(cls):
            name = f'{prefix}.{f.name}' if prefix else f.name
            kind = rows[name][0]
            default = getattr(cls(), f.name)
            if kind.endswith('_array'):
                assert isinstance(default, tuple), name
                assert all(isinstance(v, kinds[kind[:-6]]) for v in default), name
            else:
                assert type(default) is kinds[kind], name


def _every_field():
    seen = set()
    for node in reference.node_names():
        for _, cls in [*node_groups(node).values(), *shell_groups(node).values()]:
            for f in dataclasses.fields(cls):
                if (cls, f.name) not in seen:
                    seen.add((cls, f.name))
                    yield cls, f


def _raises(cls, name, value) -> bool:
    try:
        check_field(cls, name, value)
    except ParamsError:
        return True
    return False


def test_validators_mean_what_the_field_checks_do():
    # Each rendered validator is checked at its edge against check_field, the check the nodes
    # and tools apply: an inclusive bound accepts its end value and rejects one step beyond,
    # an exclusive one rejects the end value; one_of accepts each choice and nothing else.
    checked = 0
    for cls, f in _every_field():
        step = 1 if reference._type_name(cls, f) == 'int' else 1e-6
        for rule, args in reference.validation(cls, f).items():
            checked += 1
            if rule == 'bounds<>':
                low, high = args
                assert not _raises(cls, f.name, low) and not _raises(cls, f.name, high)
                assert _raises(cls, f.name, low - step) and _raises(cls, f.name, high + step)
            elif rule == 'gt<>':
                assert _raises(cls, f.name, args[0]) and not _raises(cls, f.name, args[0] + step)
            elif rule == 'gt_eq<>':
                assert not _raises(cls, f.name, args[0]) and _raises(cls, f.name, args[0] - step)
            elif rule == 'lt_eq<>':
                assert not _raises(cls, f.name, args[0]) and _raises(cls, f.name, args[0] + step)
            elif rule == 'one_of<>':
                assert all(not _raises(cls, f.name, c) for c in args[0])
                assert _raises(cls, f.name, 'no-such-choice')
            else:
                raise AssertionError(f'{cls.__name__}.{f.name}: unexpected validator {rule}')
    assert checked > 50  # the registry has well over fifty ranged or enumerated fields


def test_topics_page_lists_the_topics_module():
    rows = _page_rows((DOCS / 'topics.md').read_text())
    assert {name: cells[0] for name, cells in rows.items()} == \
        {t.name: t.type_name for t in TOPICS}


# --- README and links ----------------------------------------------------------------------

def test_readme_is_a_front_door():
    size = len(README.read_bytes())
    assert size <= README_LIMIT, f'README.md is {size} bytes; the limit is {README_LIMIT}'


def test_ci_runs_the_readme_test_command():
    readme = README.read_text()
    assert 'make test' in readme and 'make demo' in readme
    assert 'make test' in (ROOT / '.ci' / 'run').read_text()
    # make demo is what the README says it is: the lockstep graph, recorded and analysed.
    demo = (ROOT / 'Makefile').read_text().split('\ndemo:', 1)[1].split('\n\n', 1)[0]
    assert 'fj-run config/default.yaml --lockstep' in demo and '--analyze' in demo


def _slug(heading: str) -> str:
    # GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens.
    text = re.sub(r'[^\w\- ]', '', heading.strip().lower())
    return text.replace(' ', '-')


def _anchors(path: Path) -> set[str]:
    text = re.sub(r'```.*?```', '', path.read_text(), flags=re.S)
    return {_slug(m.group(1)) for m in re.finditer(r'^#+ (.+)$', text, flags=re.M)}


def _links(path: Path) -> list[str]:
    text = re.sub(r'```.*?```', '', path.read_text(), flags=re.S)
    text = re.sub(r'`[^`\n]*`', '', text)
    return re.findall(r'\]\(([^)\s]+)\)', text)


def test_relative_links_resolve():
    bad = []
    count = 0
    for md in _markdown_files():
        for link in _links(md):
            if re.match(r'^[a-z]+:', link):
                continue  # http(s), mailto: not ours to check
            count += 1
            target, _, anchor = link.partition('#')
            path = (md.parent / target).resolve() if target else md
            if not path.exists():
                bad.append(f'{md.relative_to(ROOT)}: {link} (no such file)')
            elif anchor and path.suffix == '.md' and anchor not in _anchors(path):
                bad.append(f'{md.relative_to(ROOT)}: {link} (no such heading)')
    assert count > 40  # the README and the docs link to each other throughout
    assert not bad, '\n'.join(bad)


def test_link_check_catches_a_dangling_link(tmp_path):
    page = tmp_path / 'page.md'
    page.write_text('# Title\n\n[ok](#title), [gone](missing.md), `[code](x.md)`\n')
    assert _links(page) == ['#title', 'missing.md']
    assert _anchors(page) == {'title'}


# --- parameter overrides in examples -------------------------------------------------------

_OVERRIDE = re.compile(r"(?<![\w.*/-])([A-Za-z_*]\w*)\.([A-Za-z_][\w.]*):=([^\s'\"`\])]+)")


def _help_texts() -> dict[str, str]:
    # The CLIs' help: module docstrings (their argparse descriptions) and the description=,
    # epilog= and help= strings, read from the source so that no CLI has to run.
    out = {}
    for path in sorted((ROOT / 'fj_control' / 'tools' / 'cli').glob('*.py')):
        tree = ast.parse(path.read_text())
        texts = [ast.get_docstring(tree) or '']
        for node in ast.walk(tree):
            if isinstance(node, ast.keyword) and node.arg in ('help', 'description', 'epilog'):
                if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                    texts.append(node.value.value)
        out[str(path.relative_to(ROOT))] = '\n'.join(texts)
    return out


def _code_texts() -> dict[str, str]:
    out = {}
    for md in _markdown_files():
        text = md.read_text()
        code = re.findall(r'```.*?```', text, flags=re.S) + re.findall(r'`[^`\n]+`', text)
        out[str(md.relative_to(ROOT))] = '\n'.join(code)
    return out


def override_examples() -> list[tuple[str, str, list[str]]]:
    """Every ``NODE.PARAM:=VALUE`` example: (where, override, the params files of its line)."""
    out = []
    for where, text in {**_code_texts(), **_help_texts()}.items():
        for line in text.splitlines():
            files = [str(ROOT / f) for f in re.findall(r'config/\w+\.yaml', line)]
            for m in _OVERRIDE.finditer(line):
                if m.group(1).isupper():
                    continue  # a placeholder: NODE.PARAM:=VALUE
                # 'a|b' in a help text offers alternatives: each must be accepted.
                for value in m.group(3).split('|'):
                    out.append((where, f'{m.group(1)}.{m.group(2)}:={value}',
                                files or [str(CONFIG / 'default.yaml')]))
    return out


def test_override_examples_are_accepted():
    examples = override_examples()
    found = {text for _, text, _ in examples}
    # The examples the docs rely on are found (the scan itself works) ...
    assert {'controller.torque_limit:=1e5', '*.executor:=events'} <= found
    bad = []
    for where, text, files in examples:
        try:
            check_params(files, [text])
        except ParamsError as exc:
            bad.append(f'{where}: {text}: {exc}')
    assert not bad, '\n'.join(bad)


def test_override_check_refuses_a_torque_limit_beyond_the_effort_limit():
    # ... and the check refuses the example these pages used to give.
    with pytest.raises(ParamsError, match='effort_limit'):
        check_params([CONFIG / 'paper.yaml'], ['controller.torque_limit:=1e9'])


# --- measured numbers of docs/method.md ----------------------------------------------------

METHOD = DOCS / 'method.md'


def test_paper_exit_times_are_the_documented_ones():
    text = METHOD.read_text()
    m = re.search(r'at \*\*([\d.]+) s\*\* for y_d = sin 2t and \*\*([\d.]+) s\*\* for the '
                  r'step\s+when the torque is limited only by the physical `effort_limit`', text)
    assert m, 'docs/method.md no longer states the exit times in the expected sentence'
    documented = {'sine': float(m.group(1)), 'step': float(m.group(2))}
    override = ['controller.torque_limit:=1e5']
    for scenario, extra in (('sine', []), ('step', [CONFIG / 'scenario_step.yaml'])):
        files = [CONFIG / 'paper.yaml', *extra]
        check_params(files, override)  # the documented command is accepted as it stands
        # 0.4 s covers both exits (~0.37 s) and stays well under a second of simulated time.
        metrics = run_metrics(closed_loop(files, override).run(0.4))
        measured = metrics['first_bound_exit_time']
        assert measured is not None, f'{scenario}: the bound was held for 0.4 s'
        # Samples are 1 ms apart and the page gives them to the ms: the documented time must
        # be the very sample (half a period of slack for rounding), not merely a near one.
        assert abs(measured - documented[scenario]) < 0.5e-3, (scenario, measured)


def _documented_limits() -> dict[str, int]:
    out = {}
    for line in METHOD.read_text().splitlines():
        m = re.match(r'^\| (sin 2t|0\.5 rad step) \|.*\| (\d+) N·m \|$', line)
        if m:
            out['sine' if m.group(1) == 'sin 2t' else 'step'] = int(m.group(2))
    return out


def _holds_after_t1(files, limit: float, duration: float) -> bool:
    loop = closed_loop(files, [f'controller.torque_limit:={limit!r}'])
    run = loop.run(duration)
    s = run.signals
    late = s['time'] >= run.settling_time
    finite = np.all(np.isfinite(s['error'])) and np.all(np.isfinite(s['torque_command']))
    # The user's error q - y_d against rho_inf: a restart begins rho again at rho(0) and the
    # law's reference again at the joint, and a run that restarts its way through a loss
    # does not hold the prescribed bound.
    final = loop.groups['controller']['performance'].final_bound
    user_error = s['link_angle'][late] - s['reference'][late]
    return bool(finite and np.all(np.abs(user_error) < final))


def test_smallest_torque_limits_are_the_documented_ones():
    limits = _documented_limits()
    assert set(limits) == {'sine', 'step'}, limits
    for scenario, extra in (('sine', []), ('step', [CONFIG / 'scenario_step.yaml'])):
        files = [CONFIG / 'default.yaml', *extra]
        limit = limits[scenario]
        # The documented limit holds over the documented 10 s (about 0.6 s of CPU each) ...
        assert _holds_after_t1(files, float(limit), 10.0), (scenario, limit)
        # ... and is the smallest at its 1 N m resolution: less loses the bound. A loss is
        # final (the saturated start-up throws the error out and it diverges), so 1.5 s
        # (1 s after T1) shows it; the page's claim is over 10 s, of which this is a prefix.
        for less in (limit - 1.0, limit - 5.0):
            assert not _holds_after_t1(files, less, 1.5), (scenario, less)
