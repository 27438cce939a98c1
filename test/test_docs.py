# SPDX-License-Identifier: BSD-3-Clause
"""The docs say what the code does: the parameter tables are the generated ones, and every
command the README shows at the start of a line exists."""

from pathlib import Path
import re
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1]


def test_parameter_tables_are_the_generated_ones():
    out = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'params-table'],
                         capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert out.returncode == 0, out.stderr
    generated = [line for line in out.stdout.splitlines() if line.startswith('|')]
    documented = set((ROOT / 'docs' / 'parameters.md').read_text().splitlines())
    missing = [line for line in generated if line not in documented]
    assert len(generated) > 100 and not missing, \
        f'{len(missing)} rows differ; regenerate with impact_qp params-table: {missing[:3]}'


def test_readme_commands_run_as_written():
    """Every `.venv/bin/impact_qp SUB` line of the README names a subcommand whose --help
    works (the cheap check of "every command written in the README runs")."""
    text = (ROOT / 'README.md').read_text()
    subs = sorted(set(re.findall(r'\.venv/bin/impact_qp ([a-z][a-z_-]+)', text)))
    assert subs, 'the README shows no .venv/bin/impact_qp command'
    for sub in subs:
        out = subprocess.run([sys.executable, '-m', 'impact_qp.cli', sub, '--help'],
                             capture_output=True, text=True, timeout=120, cwd=str(ROOT))
        assert out.returncode == 0 and 'usage' in (out.stdout + out.stderr).lower(), \
            (sub, out.stdout[-500:], out.stderr[-500:])


def _cells(line: str) -> int:
    """Cells of a Markdown table row (an escaped bar or one inside backticks does not split)."""
    text = re.sub(r'`[^`]*`', '``', line.replace('\\|', ''))
    return text.strip().strip('|').count('|') + 1


def test_every_table_row_has_its_header_cells():
    """A `|` inside a cell (|τ| in a description, say) ends the cell and shifts the row."""
    bad = []
    for path in sorted((ROOT / 'docs').glob('*.md')) + [ROOT / 'README.md']:
        header, fenced = None, False
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if line.startswith('```'):
                fenced = not fenced
            if fenced or not line.startswith('|'):
                header = None
                continue
            if header is None:
                header = _cells(line)
            elif _cells(line) != header:
                bad.append(f'{path.name}:{number}: {_cells(line)} cells, header {header}')
    assert not bad, bad
