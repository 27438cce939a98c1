# SPDX-License-Identifier: BSD-3-Clause
"""Every number that README.md and docs/*.md state, and what backs it.

The docs are cut into blocks: a paragraph, a list item, a table row (a line that starts and
ends with a bar; a wrapped line that starts with |δτ| is prose), a fenced code block. Code
blocks and inline code are commands, not claims. A block that states a number is backed when
it:

- cites a test (``test/test_x.py`` or ``test_x.py``, a file that exists), whose assertions hold
  the number: ``tested``;
- is registered in ``HELD_BY`` below: the test that asserts it, for claims whose block does not
  name the test: ``tested``;
- names the run it reports: a commit ("at commit abc1234"; a hash of digits only counts after
  the word commit) and a command, an inline code span that starts with one of COMMAND_WORDS
  (``impact_qp experiment ...``, not the module path ``impact_qp.core``; environment
  assignments, ``nice -n N`` and ``.venv/bin/`` before it are skipped) or, for a paragraph, a
  line of the code block shown last before it in its section ("The runs were made at commit
  abc1234" under the command they ran): ``measured``. A block is also measured when a prose
  paragraph before it in its section names a run (the intro of a table or a list),
  up to the next paragraph that opens with a bold title (**Soak.** starts a new part of the
  section, backed only by the run it names itself); a list item that names a run backs only
  itself;
- is a generated table (docs/parameters.md, checked against the declarations by
  test/test_docs.py), or a row of it copied without its node column into a node's doc:
  ``generated``.

Numbers that are definitions, not claims, are not counted (each rule narrow, and checked
against the source it names, so a stale value is counted again):

- a parameter's declared default or range repeated in a table row whose first cell names the
  parameter (docs/parameters.md, generated from the declarations);
- a parameter's default written after its name: `name` (0.05 m/s), `name` (default 0.08),
  `name` = 5 ms, [`low`, `high`] = [0.08, 0.25];
- the paper's symbols set to a configured value (c = 0.8, μ = 0.7, δt = 5 ms, f* = 57 N,
  |δτ| ≤ 200 Nm, c_max = 0.9), and a rate equal to a configured control or physics rate
  (200 Hz control, 1 kHz physics): the value must be the default of the parameter the symbol
  stands for, or a value config/*.yaml gives it;
- a code constant beside its value, 50 ms (`REPUBLISH_PERIOD_S`) or `CONTACT_FORCE_EPS`,
  1e-9 N: a module-level constant of impact_qp/, sim_bridge/ or a test with that value;
- a goal, in a block or under a heading that speaks of goals: a number after ≤ or "at most",
  or before "goal";
- versions (Python 3.11 or 3.12, Ubuntu 24.04, Fast DDS 2.14), commit hashes, equation,
  figure, section and issue numbers, the size of a modelled shape (a 2 × 2 × 0.1 m box) or of
  a matrix (the 6 x n Jacobian).

``python test/claims.py`` prints every numeric block with its backing and the unbacked ones
last; test/test_claims.py checks that every cited and registered test exists and that no
block is unbacked.
"""

import re
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / 'README.md'] + sorted((ROOT / 'docs').glob('*.md'))
GENERATED = {'parameters.md'}

# A number worth a claim: a decimal, a percentage, a multiple, or a number with a unit.
NUMBER = re.compile(r'(?<![\w.])\d+(?:\.\d+)?(?:e-?\d+)?(?:\s?(?:%|×|x\b|N\b|Nm\b|m/s\b|µs\b|'
                    r'ms\b|s\b|Hz\b|kHz\b))|(?<![\w.])\d+\.\d+(?![\w.])')
COMMIT = re.compile(r'\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b'
                    r'|(?<=commit )[0-9a-f]{7,40}\b')
# A version, not a figure: Python 3.12, Ubuntu 24.04.
VERSION = re.compile(r'\b(?:Python|Ubuntu|Jazzy|ROS 2|Fast DDS|numpy|version)\s+\d+(?:\.\d+)+'
                     r'(?:(?:\s+or\s+|-)\d+(?:\.\d+)+)?')
# A goal, not a result: in a block (or under a heading) that speaks of goals, a number after ≤
# or "at most", or right before "goal" (the 1.5× goal).
GOAL = re.compile(r'(?:≤|\bat most)\s*\**\d+(?:\.\d+)?|\d+(?:\.\d+)?\s?×?(?= goal\b)')
TEST_FILE = re.compile(r'\b(test_[a-z0-9_]+)\.py\b')
INLINE_CODE = re.compile(r'`[^`]*`')
COMMAND_WORDS = ('impact_qp', 'bash scripts/run.sh', 'scripts/run.sh', 'bench/', 'python',
                 'ros2 ', 'pytest')

# Claims whose block does not name its test: (file, a phrase of the block) -> test node id.
HELD_BY = {
    ('README.md', 'within 0.3 % of the bound'):
        'test_closed_loop.py::test_impact_aware_keeps_bounds_over_20_wall_positions_at_near_'
        'maximal_speed',
    ('README.md', '0.81 of the'):
        'test_closed_loop.py::test_the_robust_default_keeps_bounds_over_20_wall_positions_at_'
        'its_own_speed',
    ('experiment.md', 'within 1.003 × the bound'):
        'test_robust.py::test_the_outcome_thresholds_are_the_documented_ones',
    ('experiment.md', 'more than 1.003 × the impulsive-torque bound'):
        'test_robust.py::test_the_outcome_thresholds_are_the_documented_ones',
    ('experiment.md', 'the mean force of the last 0.5 s is more than 5 % off f*'):
        'test_robust.py::test_the_outcome_thresholds_are_the_documented_ones',
    ('experiment.md', '`post_impact_force_std_N` (last 0.5 s)'):
        'test_robust.py::test_the_outcome_thresholds_are_the_documented_ones',
    ('study.md', 'within 1.003 × the 200 Nm bound'):
        'test_robust.py::test_the_outcome_thresholds_are_the_documented_ones',
    ('study.md', '368 samples without failure are the fewest'):
        'test_robust.py::test_a_certificate_needs_its_samples_without_failure',
    ('study.md', 'keeps every impact within 0.3 % of its'):
        'test_closed_loop.py::test_impact_aware_keeps_bounds_over_20_wall_positions_at_near_'
        'maximal_speed',
    ('study.md', 'P(ratio ≤ 1.05) with 95 % Clopper-Pearson'):
        'test_study.py::test_statistics_of_rows',
    ('study.md', 'P(|f − f*| ≤ 5 %) uses the mean force over the last 0.5 s'):
        'test_robust.py::test_the_outcome_thresholds_are_the_documented_ones',
    ('study.md', 'The default set (`config/uncertainty.yaml`): wall distance'):
        'test_claims.py::test_the_default_set_is_the_one_study_md_states',
    ('visualize.md', '| `--slow-before`, `--slow-after` | 0.1, 0.2 |'):
        'test_viz.py::test_frame_times_slow_down_around_each_impact',
    ('results.md', 'within 0.3 % while going as fast'):
        'test_closed_loop.py::test_impact_aware_keeps_bounds_over_20_wall_positions_at_near_'
        'maximal_speed',
}


def _values(text):
    """The numeric values written in a text."""
    return {float(v) for v in re.findall(r'\d+(?:\.\d+)?(?:e-?\d+)?', text)}


def declared(cells_of):
    """Parameter name -> the values of some cells of its rows in docs/parameters.md."""
    out = {}
    for line in (ROOT / 'docs' / 'parameters.md').read_text().splitlines():
        cells = [c.strip() for c in line.replace('\\|', ' ').strip().strip('|').split('|')]
        if len(cells) >= 5 and re.fullmatch(r'`\w+`', cells[0]):
            name = cells[0].strip('`')
            out[name] = out.get(name, set()) | _values(' '.join(cells_of(cells)))
    return out


def configured():
    """Parameter name -> the values config/*.yaml gives it."""
    out = {}

    def walk(node):
        for key, value in (node.items() if isinstance(node, dict) else ()):
            values = value if isinstance(value, list) else [value]
            numeric = {float(v) for v in values
                       if isinstance(v, (int, float)) and not isinstance(v, bool)}
            out[key] = out.get(key, set()) | numeric
            walk(value)

    for path in sorted((ROOT / 'config').glob('*.yaml')):
        walk(yaml.safe_load(path.read_text()))
    return out


def generated_rows():
    """The rows of docs/parameters.md, and the same rows without the node column (the tables
    of one node's parameters, `impact_qp params-table --node NAME`, copied into its doc)."""
    rows = set()
    for line in (ROOT / 'docs' / 'parameters.md').read_text().splitlines():
        if line.startswith('| `'):
            cells = line.split(' | ')
            rows |= {line, ' | '.join([cells[0]] + cells[2:])}
    return rows


GENERATED_ROWS = generated_rows()
DECLARED = declared(lambda cells: cells[3:5])     # default and range
DEFAULTS = declared(lambda cells: cells[3:4])
CONFIGURED = configured()
# The set-up of a run written with the paper's symbols: the symbol (or the phrase) names the
# parameters it stands for, and the value counts as a setting, not a claim, only if it is one
# of those parameters' defaults (docs/parameters.md) or a value config/*.yaml gives them.
SETTINGS = [
    (r'(?<![\w̄])c\s*=\s*', ('restitution', 'restitution_max')),
    (r'c̄\s*=?\s*', ('restitution_max',)),
    (r'c_max\s*=\s*', ('uncertainty_restitution_max',)),
    (r'μ\s*=\s*', ('friction', 'friction_mu')),
    (r'δt\s*=\s*', ('impact_duration_s', 'impact_duration')),
    (r'Δt\s*=\s*', ('impact_duration_s',)),
    (r'f\*\s*=\s*', ('desired_force',)),
    (r'\|δτ\|\s*≤\s*', ('impulsive_torque_max',)),
]
# A rate equal to the control or physics rate of a config (200 Hz control, 1 kHz physics) is
# that setting.
RATE = re.compile(r'(?<![\w.])(\d+(?:\.\d+)?)\s?(kHz|Hz)\b')
RATES = ('control_rate_hz', 'physics_rate_hz')
SI = {'ms': 1e-3, 'mm': 1e-3, 'µs': 1e-6, 'g': 1e-3, 'kHz': 1e3, '%': 1e-2}


def _rate(match):
    return ' ' if _is_setting(match.group(1), match.group(2), RATES) else match.group(0)


def _is_setting(value, unit, params):
    value = float(value) * SI.get(unit or '', 1.0)
    return any(abs(value - v) <= 1e-9 * max(1.0, abs(v))
               for p in params for v in DEFAULTS.get(p, set()) | CONFIGURED.get(p, set()))


def _drop_settings(prose):
    """The prose without the settings of SETTINGS."""
    def drop(params):
        def repl(match):
            if not _is_setting(match.group('v'), match.group('u'), params):
                return match.group(0)
            return match.group('pre') + ' '
        return repl
    for symbol, params in SETTINGS:
        prose = re.sub(f'(?P<pre>{symbol})(?P<v>\\d+(?:\\.\\d+)?)\\s?(?P<u>ms|Nm|N|s)?\\b',
                       drop(params), prose)
    return prose


# A parameter's default written after its name: `name` (0.05 m/s), `name` (default 0.08 m/s),
# `name` = 0.01 m, `tip_mass` = 1 g, [`low`, `high`] = [0.08, 0.25]; the value (in SI units)
# must be the parameter's default in docs/parameters.md.
DEFAULT_AFTER_NAME = re.compile(r'`(\w+)`\s*(?:\(|=\s*)(?:default\s+)?\**(\d+(?:\.\d+)?)'
                                r'(?:\s?(ms|mm|g)\b)?')
DEFAULTS_AFTER_NAMES = re.compile(r'\[`(\w+)`, `(\w+)`\]\s*=\s*\[(\d+(?:\.\d+)?), '
                                  r'(\d+(?:\.\d+)?)\]')
# A code constant written beside its value: 50 ms (`REPUBLISH_PERIOD_S`), `NAME`, 1e-9 N; the
# value must be the constant's (a module-level NAME = number of the package).
CONSTANT_AFTER_VALUE = re.compile(r'(\d+(?:\.\d+)?(?:e-?\d+)?)\s?(ms|µs|s|N|Nm|mm|m|g|%)?\s*'
                                  r'\(`([A-Z][A-Z0-9_]+)`[,)]')
CONSTANT_BEFORE_VALUE = re.compile(r'`([A-Z][A-Z0-9_]+)`(?:,| =)\s*(\d+(?:\.\d+)?(?:e-?\d+)?)'
                                   r'\s?(ms|µs|s|N|Nm|m|g)?\b')
# The size of a modelled shape or a matrix: a 2 × 2 × 0.1 m box, the 6 x n Jacobian.
SIZE = re.compile(r'\d+(?:\.\d+)?(?: × \d+(?:\.\d+)?){2} m\b|\b\d+ [x×] [a-z]\b')


def constants():
    """NAME -> value of the module-level numeric constants of the package's modules and of the
    tests (a test's constant is the bound it holds)."""
    out = {}
    for path in sorted((ROOT / 'impact_qp').rglob('*.py')) + sorted(
            (ROOT / 'sim_bridge').rglob('*.py')) + sorted((ROOT / 'test').glob('test_*.py')):
        for name, value in re.findall(r'(?m)^([A-Z][A-Z0-9_]+)\s*=\s*(-?\d+(?:\.\d+)?(?:e-?\d+)?)'
                                      r'\s*(?:#.*)?$', path.read_text()):
            out.setdefault(name, set()).add(float(value))
    return out


CONSTANTS = constants()


def _same(value, values):
    return any(abs(value - v) <= 1e-9 * max(1.0, abs(v)) for v in values)


def _default_after_name(match):
    name, value = match.group(1), float(match.group(2)) * SI.get(match.group(3) or '', 1.0)
    return ' ' if _same(value, DEFAULTS.get(name, ())) else match.group(0)


def _defaults_after_names(match):
    low, high = (float(v) for v in match.group(3, 4))
    keep = _same(low, DEFAULTS.get(match.group(1), ())) and \
        _same(high, DEFAULTS.get(match.group(2), ()))
    return ' ' if keep else match.group(0)


def _constant_before_value(match):
    value = float(match.group(2)) * SI.get(match.group(3) or '', 1.0)
    return ' ' if _same(value, CONSTANTS.get(match.group(1), ())) else match.group(0)


def _constant_after_value(match):
    value = float(match.group(1)) * SI.get(match.group(2) or '', 1.0)
    return ' ' if _same(value, CONSTANTS.get(match.group(3), ())) else match.group(0)


def not_declarations(block, found):
    """The numbers of a block that are not a parameter's declared default or range.

    A table row whose first cell is a parameter's name (`name`, or names) repeats its
    declaration: numbers equal to that parameter's default or range in docs/parameters.md
    (generated and checked by test/test_docs.py) are left out; other numbers still count.
    """
    first = re.match(r'\|\s*((?:`\w+`,?\s*)+)\|', block)
    names = re.findall(r'`(\w+)`', first.group(1)) if first else []
    if not names or any(n not in DECLARED for n in names):
        return found
    values = set().union(*(DECLARED[n] for n in names))
    return [n for n in found if float(re.match(r'[\d.]+(?:e-?\d+)?', n).group(0)) not in values]


def blocks(text):
    """(heading, block text) of a markdown text; a code block is one block starting with ```."""
    heading, current, fenced, code = '', [], False, []
    for line in text.splitlines():
        if line.startswith('```'):
            fenced = not fenced
            if current:
                yield heading, '\n'.join(current)
                current = []
            if not fenced:
                yield heading, '```\n' + '\n'.join(code)
            code = []
            continue
        if fenced:
            code.append(line)
            continue
        # A table row starts and ends with a bar (a wrapped line may start with |δτ|).
        row = line.startswith('|') and line.rstrip().endswith('|')
        starts_item = row or re.match(r'\s*(?:[-*]|\d+\.)\s', line)
        if line.startswith('#'):
            if current:
                yield heading, '\n'.join(current)
            heading, current = line.lstrip('#').strip(), []
        elif not line.strip() or starts_item:
            if current:
                yield heading, '\n'.join(current)
            current = [line] if line.strip() else []
        else:
            current.append(line)
    if current:
        yield heading, '\n'.join(current)


def numbers(block, heading=''):
    """The claim-like numbers of a block, inline code, links and image paths removed."""
    prose = DEFAULT_AFTER_NAME.sub(_default_after_name, block)
    prose = DEFAULTS_AFTER_NAMES.sub(_defaults_after_names, prose)
    prose = CONSTANT_AFTER_VALUE.sub(_constant_after_value, prose)
    prose = CONSTANT_BEFORE_VALUE.sub(_constant_before_value, prose)
    prose = SIZE.sub(' ', prose)
    prose = INLINE_CODE.sub(' ', prose)
    prose = _drop_settings(prose)
    prose = re.sub(r'\]\([^)]*\)', ']', prose)
    prose = COMMIT.sub(' ', prose)
    prose = VERSION.sub(' ', prose)
    if re.search(r'\bgoals?\b', prose + ' ' + heading):
        prose = GOAL.sub(' ', prose)
    prose = RATE.sub(_rate, prose)
    prose = re.sub(r'(?i)\b(?:eq(?:uation)?s?\.?|fig(?:ure)?s?\.?|section|issue|#)\s*[\d/, -]+',
                   ' ', prose)
    prose = re.sub(r'\(\d+\)(?:-\(\d+\))?', ' ', prose)     # equation numbers (19)-(20)
    return [m.group(0) for m in NUMBER.finditer(prose)]


def names_a_run(block, shown=''):
    """True if the block names a commit and a command: an inline code span that starts with
    one of COMMAND_WORDS (`impact_qp experiment ...`, not the module path `impact_qp.core`), or
    for a paragraph, a line of the code block shown last before it in its section (``shown``:
    "The runs were made at commit abc1234" under the command they ran)."""
    commands = [c.strip('`').strip() for c in INLINE_CODE.findall(block)]
    commands += [line.strip() for line in shown.splitlines()]
    # environment assignments before a command (PYTHONPATH=<...>, PYTHON=python3.12), a
    # scheduling prefix (nice -n 10) and the checkout's .venv/bin/ are not part of its name
    commands = [re.sub(r'^(?:(?:\w+=(?:<[^>]*>|\S+)|nice(?:\s+-n\s*-?\d+)?)\s+)*'
                       r'(?:\S*\.venv/bin/)?', '', c) for c in commands]
    return bool(COMMIT.search(block)) and any(
        c.startswith(w) and (w.endswith((' ', '/')) or c[len(w):len(w) + 1] in ('', ' '))
        for c in commands for w in COMMAND_WORDS)


def is_paragraph(block):
    """True for prose, not a list item or a table row."""
    return not re.match(r'\s*(?:[-*]\s|\||\d+\.\s)', block)


def cited_tests(block):
    return sorted({f'{name}.py' for name in TEST_FILE.findall(block)})


def classify():
    """[(file, heading, block, numbers, backing, detail)] for every block with a number."""
    out = []
    for path in DOCS:
        name = path.name
        items = list(blocks(path.read_text()))
        last_paragraph, shown = {}, {}
        for heading, block in items:
            if block.startswith('```'):
                shown[heading] = block[3:]
                continue
            if is_paragraph(block) and names_a_run(block, shown.get(heading, '')):
                runs = True
            else:
                runs = names_a_run(block)
            found = not_declarations(block, numbers(block, heading))
            # The run a block reports is named in it or in a prose paragraph before it in its
            # section (the intro of a table or a list); a list item that names a run backs only
            # itself, and a paragraph that opens with a bold title (**Soak.**) starts a new
            # part of the section, backed only by what it names itself.
            introduced = last_paragraph.get(heading, False)
            if is_paragraph(block):
                titled = block.startswith('**')
                last_paragraph[heading] = runs or (introduced and not titled)
            if not found:
                continue
            held = [t for (f, phrase), t in HELD_BY.items()
                    if f == name and phrase in ' '.join(block.split())]
            if name in GENERATED or block in GENERATED_ROWS:
                backing, detail = 'generated', 'test_docs.py'
            elif cited_tests(block) or held:
                backing, detail = 'tested', ', '.join(cited_tests(block) + held)
            elif runs or introduced:
                backing, detail = 'measured', heading
            else:
                backing, detail = 'unbacked', ''
            out.append((name, heading, block, found, backing, detail))
    return out


def main():
    rows = classify()
    counts = {}
    for name, heading, block, found, backing, detail in rows:
        counts[backing] = counts.get(backing, 0) + 1
        if backing != 'unbacked':
            print(f'{backing:9s} {name}: {", ".join(found[:6])} <- {detail}')
    unbacked = [r for r in rows if r[4] == 'unbacked']
    for name, heading, block, found, _, _ in unbacked:
        first = ' '.join(block.split())[:110]
        print(f'UNBACKED  {name} [{heading}]: {", ".join(found[:6])} :: {first}')
    print('blocks with numbers:', ', '.join(f'{k} {v}' for k, v in sorted(counts.items())))
    return 1 if unbacked else 0


if __name__ == '__main__':
    sys.exit(main())
