# SPDX-License-Identifier: BSD-3-Clause
"""Every number that README.md and docs/*.md state, and what backs it.

The docs are cut into blocks (a paragraph, a list item, a table row; code blocks and inline
code are commands, not claims). A block that states a number is backed when it:

- cites a test (``test/test_x.py`` or ``test_x.py``, a file that exists), whose assertions hold
  the number: ``tested``;
- names the command and the commit of the run it reports, itself or in its section (the
  paragraph under the same heading that says "at commit abc1234" with a command in
  backticks): ``measured``;
- is a generated table (docs/parameters.md, checked against the declarations by
  test/test_docs.py): ``generated``;
- is registered in ``HELD_BY`` below: the test that asserts it, for claims whose block does not
  name the test.

``python test/claims.py`` prints every numeric block with its backing and the unbacked ones
last; test/test_claims.py checks that every cited and registered test exists.
"""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / 'README.md'] + sorted((ROOT / 'docs').glob('*.md'))
GENERATED = {'parameters.md'}

# A number worth a claim: a decimal, a percentage, a multiple, or a number with a unit.
NUMBER = re.compile(r'(?<![\w.])\d+(?:\.\d+)?(?:e-?\d+)?(?:\s?(?:%|×|x\b|N\b|Nm\b|m/s\b|µs\b|'
                    r'ms\b|s\b|Hz\b|kHz\b))|(?<![\w.])\d+\.\d+(?![\w.])')
COMMIT = re.compile(r'\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b')
TEST_FILE = re.compile(r'\b(test_[a-z0-9_]+)\.py\b')
INLINE_CODE = re.compile(r'`[^`]*`')
COMMAND_WORDS = ('impact_qp', 'scripts/run.sh', 'bench/', 'python', 'ros2 ', 'pytest')

# Claims whose block does not name its test: (file, a phrase of the block) -> test node id.
HELD_BY = {
    ('README.md', 'within 0.3 % of the bound'):
        'test_closed_loop.py::test_impact_aware_keeps_bounds_over_20_wall_positions_at_near_'
        'maximal_speed',
    ('README.md', '0.81 of the'):
        'test_closed_loop.py::test_the_robust_default_keeps_bounds_over_20_wall_positions_at_'
        'its_own_speed',
    ('results.md', 'within 0.3 % while going as fast'):
        'test_closed_loop.py::test_impact_aware_keeps_bounds_over_20_wall_positions_at_near_'
        'maximal_speed',
}


def blocks(text):
    """(heading, block text) of a markdown text, code blocks left out."""
    heading, current, fenced = '', [], False
    for line in text.splitlines():
        if line.startswith('```'):
            fenced = not fenced
            if current:
                yield heading, '\n'.join(current)
                current = []
            continue
        if fenced:
            continue
        starts_item = line.startswith('|') or re.match(r'\s*(?:[-*]|\d+\.)\s', line)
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


def numbers(block):
    """The claim-like numbers of a block, inline code, links and image paths removed."""
    prose = INLINE_CODE.sub(' ', block)
    prose = re.sub(r'\]\([^)]*\)', ']', prose)
    prose = COMMIT.sub(' ', prose)
    prose = re.sub(r'(?i)\b(?:eq(?:uation)?s?\.?|fig(?:ure)?s?\.?|section|issue|#)\s*[\d/, -]+',
                   ' ', prose)
    prose = re.sub(r'\(\d+\)(?:-\(\d+\))?', ' ', prose)     # equation numbers (19)-(20)
    return [m.group(0) for m in NUMBER.finditer(prose)]


def names_a_run(block):
    """True if the block names a commit and a command."""
    code = ' '.join(INLINE_CODE.findall(block))
    return bool(COMMIT.search(block)) and any(w in code or w in block for w in COMMAND_WORDS)


def cited_tests(block):
    return sorted(set(TEST_FILE.findall(block)))


def classify():
    """[(file, heading, block, numbers, backing, detail)] for every block with a number."""
    out = []
    for path in DOCS:
        name = path.name
        items = list(blocks(path.read_text()))
        sections = {}
        for heading, block in items:
            sections.setdefault(heading, []).append(block)
        measured_sections = {h for h, bs in sections.items() if any(names_a_run(b) for b in bs)}
        for heading, block in items:
            found = numbers(block)
            if not found:
                continue
            held = [t for (f, phrase), t in HELD_BY.items()
                    if f == name and phrase in ' '.join(block.split())]
            if name in GENERATED:
                backing, detail = 'generated', 'test_docs.py'
            elif cited_tests(block) or held:
                backing, detail = 'tested', ', '.join(cited_tests(block) + held)
            elif names_a_run(block) or heading in measured_sections:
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
