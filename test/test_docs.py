"""
The documentation in docs/: complete against the code, links that resolve, no outside sources.

Fast and without ROS: the parameter table of ``wirebonder_ff.core.config`` against
docs/contracts.md, every relative link of docs/*.md and README.md and every
``docs/<file>.md#<anchor>`` the code cites against the files and their headings, the core's
imports against the layer rule of docs/architecture.md, and no citation of a design file
outside the repository anywhere in the package, the scripts, the tests or the docs.
"""

import ast
import math
from pathlib import Path
import re

import pytest
from wirebonder_ff.core.parameter_table import PARAMETERS
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / 'docs'
CONTRACTS = DOCS / 'contracts.md'
MARKDOWN = sorted(DOCS.glob('*.md')) + [ROOT / 'README.md']
SOURCES = sorted(p for folder in ('wirebonder_ff', 'scripts', 'test', 'launch')
                 for p in (ROOT / folder).rglob('*.py') if '__pycache__' not in p.parts)

_FENCE = re.compile(r'^(```|~~~).*?^\1', re.M | re.S)
_LINK = re.compile(r'(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+"[^"]*")?\)')
_HEADING = re.compile(r'^(#{1,6})\s+(.+?)\s*#*\s*$', re.M)
_CITATION = re.compile(r'\bdocs/([\w.-]+\.md)(?:#([\w-]+))?')


def _prose(path):
    """Return a markdown file's text without its fenced code blocks."""
    return _FENCE.sub('', path.read_text(encoding='utf-8'))


def _slug(heading):
    """Return GitHub's anchor of a heading: lower case, punctuation dropped, spaces to -."""
    text = re.sub(r'`|\*\*?|__', '', heading).strip().lower()
    text = re.sub(r'[^\w\- ]', '', text)
    return text.replace(' ', '-')


def _anchors(path):
    """Return every anchor of a markdown file, duplicates numbered as GitHub does."""
    seen, out = {}, set()
    for match in _HEADING.finditer(_prose(path)):
        slug = _slug(match.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f'{slug}-{n}')
    return out


def _section(text, title, level=3):
    """Return the part of ``text`` under the heading ``title`` of ``level``, to the next one."""
    start = re.search(rf'^{"#" * level} {re.escape(title)}\s*$', text, re.M)
    assert start is not None, f'docs/contracts.md has no "{"#" * level} {title}" section'
    rest = text[start.end():]
    stop = re.search(rf'^#{{1,{level}}} ', rest, re.M)
    return rest if stop is None else rest[:stop.start()]


def _table_rows(section):
    """Return ``{name: [cells]}`` of the table rows whose first cell is a code name."""
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in re.split(r'(?<!\\)\|', line.strip())[1:-1]]
        if cells and re.fullmatch(r'`[^`]+`', cells[0]):
            rows[cells[0].strip('`')] = cells
    return rows


def _number(text):
    """Parse a number as written in the docs (``1e-3`` included, which YAML reads as text)."""
    return float(text)


def _is_number(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def _documented_default(cell):
    value = yaml.safe_load(cell.strip('`'))
    if isinstance(value, list) and not all(isinstance(v, str) and not _is_number(v)
                                           for v in value):
        return [_number(v) if isinstance(v, str) else v for v in value]
    if isinstance(value, str):
        try:
            return _number(value)
        except ValueError:
            return value
    return '' if value is None else value


def _same(documented, default):
    if isinstance(default, bool) or isinstance(default, str):
        return documented == default
    if isinstance(default, list) and default and isinstance(default[0], str):
        return documented == default
    if isinstance(default, list):
        return isinstance(documented, list) and len(documented) == len(default) and \
            all(math.isclose(a, b, rel_tol=1e-12) for a, b in zip(documented, default))
    return not isinstance(documented, (bool, str, list)) and \
        math.isclose(documented, default, rel_tol=1e-12)


def _type_name(default):
    if isinstance(default, bool):
        return 'bool'
    if isinstance(default, int):
        return 'integer'
    if isinstance(default, float):
        return 'double'
    if isinstance(default, str):
        return 'string'
    if default and isinstance(default[0], str):
        return 'string[]'
    return 'double[]'


def _read_only():
    """Return the nodes' read-only parameters, from the source (no rclpy import)."""
    path = ROOT / 'wirebonder_ff' / 'nodes' / 'parameters.py'
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Assign) and \
                any(getattr(t, 'id', '') == '_ALWAYS_READ_ONLY' for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError('nodes/parameters.py has no _ALWAYS_READ_ONLY table: tell '
                         'test_docs.py where the read-only parameters are declared')


@pytest.mark.parametrize('node', sorted(PARAMETERS))
def test_every_parameter_is_in_the_contracts(node):
    rows = _table_rows(_section(CONTRACTS.read_text(encoding='utf-8'), node))
    names = [spec.name for spec in PARAMETERS[node]]
    missing = [n for n in names if n not in rows]
    assert not missing, f'docs/contracts.md, {node}: parameters missing: {missing}'
    extra = sorted(set(rows) - set(names))
    assert not extra, f'docs/contracts.md, {node}: not in core/parameter_table.py: {extra}'
    for spec in PARAMETERS[node]:
        cells = rows[spec.name]
        assert len(cells) == 7, f'{node} {spec.name}: expected 7 columns, got {cells}'
        _, kind, _, default, span, read_only, _ = cells
        assert kind == _type_name(spec.default), f'{node} {spec.name}: type {kind}'
        if node != 'reproduce':  # not a node: no read-only parameters
            expected = 'yes' if spec.name in _read_only().get(node, ()) else 'no'
            assert read_only == expected, f'{node} {spec.name}: read-only {read_only}'
        documented = _documented_default(default)
        assert _same(documented, spec.default), \
            f'{node} {spec.name}: documented default {default}, table {spec.default!r}'
        if spec.choices:
            assert [c.strip() for c in span.split(',')] == list(spec.choices), \
                f'{node} {spec.name}: choices {span}'
        elif math.isfinite(spec.low) and math.isfinite(spec.high):
            low, high = (_number(v) for v in re.match(r'\[([^,]+), ([^\]]+)\]', span).groups())
            assert math.isclose(low, spec.low) and math.isclose(high, spec.high), \
                f'{node} {spec.name}: documented range {span}, table [{spec.low}, {spec.high}]'


def test_the_contract_parser_sees_a_wrong_default():
    section = '| `mass` | double | kg | `0.8` | [0.001, 1000] | yes | moving mass m [kg] |\n'
    cells = _table_rows(section)['mass']
    assert not _same(_documented_default(cells[3]), 0.9)
    assert _same(_documented_default('`2.0e-08`'), 2e-8)
    assert _same(_documented_default('`[0.01, 0.01]`'), [0.01, 0.01])
    assert _same(_documented_default("`''`"), '')


def _links():
    for path in MARKDOWN:
        for target in _LINK.findall(_prose(path)):
            if re.match(r'[a-z][a-z0-9+.-]*:', target):  # http:, https:, mailto:
                continue
            yield path, target


@pytest.mark.parametrize('path, target', list(_links()),
                         ids=lambda v: v.name if isinstance(v, Path) else v)
def test_relative_links_resolve(path, target):
    file_part, _, anchor = target.partition('#')
    resolved = (path.parent / file_part).resolve() if file_part else path
    where = path.relative_to(ROOT)
    assert resolved.exists(), f'{where}: link {target} points to a missing file'
    assert ROOT in resolved.parents or resolved == ROOT, \
        f'{where}: link {target} leaves the repository'
    if anchor and resolved.suffix == '.md':
        assert anchor in _anchors(resolved), \
            f'{where}: link {target}: no heading with anchor #{anchor} in {resolved.name}'


def test_the_docs_have_links_and_anchors():
    assert len(list(_links())) >= 10
    assert {'noilc-solver', 'end-window', 'stencils', 'domain-guard', 'global-search',
            'ilc-bf', 'targets', 'reliability-rules'} <= _anchors(DOCS / 'method.md')
    assert {'topics', 'services', 'parameters', 'resultsjson', 'learner-state-file',
            'exit-codes'} <= _anchors(CONTRACTS)
    assert _slug('results.json') == 'resultsjson'
    assert _slug('Feedforward operator `F(theta)`') == 'feedforward-operator-ftheta'


def _citations():
    for path in SOURCES:
        for number, line in enumerate(path.read_text(encoding='utf-8').splitlines(), 1):
            for name, anchor in _CITATION.findall(line):
                yield f'{path.relative_to(ROOT)}:{number}', name, anchor


@pytest.mark.parametrize('where, name, anchor', list(_citations()))
def test_code_citations_of_the_docs_resolve(where, name, anchor):
    target = DOCS / name
    assert target.exists(), f'{where} cites docs/{name}, which does not exist'
    if anchor:
        assert anchor in _anchors(target), \
            f'{where} cites docs/{name}#{anchor}: no such heading in docs/{name}'


# Written in pieces so that this file does not match itself.
_OUTSIDE = re.compile('|'.join([r'DESIGN' + r'\.md', r'\bDESIGN' + r' sections?\b',
                                r'shared' + r'/', r'paper' + r'\.md']))


def test_nothing_cites_files_outside_the_repository():
    files = SOURCES + MARKDOWN + [ROOT / 'setup.py']
    hits = [f'{p.relative_to(ROOT)}:{n}: {line.strip()}'
            for p in files
            for n, line in enumerate(p.read_text(encoding='utf-8').splitlines(), 1)
            if _OUTSIDE.search(line)]
    assert not hits, ('cite docs/*.md instead of files outside the repository:\n'
                      + '\n'.join(hits))


_ROS_MODULES = ('rclpy', 'rcl_interfaces', 'rosgraph_msgs', 'std_msgs', 'std_srvs',
                'sensor_msgs', 'diagnostic_msgs', 'builtin_interfaces', 'launch', 'ament_')


@pytest.mark.parametrize('path', sorted((ROOT / 'wirebonder_ff' / 'core').glob('*.py')),
                         ids=lambda p: p.name)
def test_the_core_imports_no_ros_and_no_outer_layer(path):
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level >= 2:
                bad.append(f'line {node.lineno}: from {"." * node.level}{node.module or ""}')
                continue
            names = [node.module or ''] if node.level == 0 else []
        else:
            continue
        for name in names:
            outer = name.startswith('wirebonder_ff') and \
                not name.startswith('wirebonder_ff.core')
            if outer or name.startswith(_ROS_MODULES):
                bad.append(f'line {node.lineno}: import {name}')
    assert not bad, f'core/{path.name} imports outside the core: {bad}'


def test_the_readme_layout_names_every_module():
    readme = (ROOT / 'README.md').read_text(encoding='utf-8')
    layout = readme[readme.index('## Layout'):]
    words = set(re.findall(r'[A-Za-z_][A-Za-z0-9_]*', layout))
    modules = [p for p in (ROOT / 'wirebonder_ff').rglob('*.py')
               if p.stem not in ('__init__', '__main__')]
    missing = sorted(str(p.relative_to(ROOT)) for p in modules if p.stem not in words)
    assert not missing, f'README.md, Layout: modules not named: {missing}'
