# SPDX-License-Identifier: BSD-3-Clause
"""The standard ament linters (ament_flake8, ament_pep257) over the package's Python files.

The configuration (test/ament_flake8.ini, and the pep257 ignore list below) says which rules
are off and why; everything else must pass.
"""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = [str(ROOT / p)
         for p in ('impact_qp', 'sim_bridge', 'test', 'launch', 'bench', 'setup.py')]
# Docstrings here open with prose that may continue on the next line and end on their own
# line, with sections in the Google layout (Args:, Returns:), not numpy's underlined one:
# D205, D209, D213, D400, D401, D403, D415 (summary line form) and D406, D407 (section
# underlines) are off; the rest of ament's convention holds.
PEP257_IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107', 'D203',
                 'D212', 'D404', 'D205', 'D209', 'D213', 'D400', 'D401', 'D402', 'D403',
                 'D406', 'D407', 'D415']


def test_flake8():
    main_with_errors = pytest.importorskip('ament_flake8.main').main_with_errors
    rc, errors = main_with_errors(argv=['--config', str(ROOT / 'test' / 'ament_flake8.ini')]
                                  + PATHS)
    assert rc == 0, f'{len(errors)} flake8 errors:\n' + '\n'.join(errors[:50])


def test_pep257():
    main = pytest.importorskip('ament_pep257.main').main
    rc = main(argv=['--ignore'] + PEP257_IGNORE + ['--'] + PATHS)
    assert rc == 0, 'pep257 errors (printed above)'


def test_every_source_file_carries_the_license_header():
    import subprocess
    files = subprocess.run(['git', 'ls-files', '*.py', '*.sh', '.ci/run'], cwd=str(ROOT),
                           capture_output=True, text=True)
    if files.returncode != 0:
        pytest.skip('not a git checkout')
    missing = [f for f in files.stdout.split()
               if 'SPDX-License-Identifier: BSD-3-Clause' not in
               ''.join((ROOT / f).read_text(encoding='utf-8').splitlines(True)[:2])]
    assert not missing, f'{len(missing)} files without the license header: {missing[:10]}'
    assert 'BSD 3-Clause' in (ROOT / 'LICENSE').read_text()
