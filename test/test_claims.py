# SPDX-License-Identifier: BSD-3-Clause
"""Every number the docs state is held by a test or names the run that measured it."""

from claims import HELD_BY, ROOT, classify


def test_every_cited_test_exists():
    rows = classify()
    missing = []
    for name, _, block, _, backing, detail in rows:
        if backing != 'tested':
            continue
        for ref in detail.split(', '):
            path, _, func = ref.partition('::')
            test = ROOT / 'test' / path
            if not test.exists() or (func and f'def {func}(' not in test.read_text()):
                missing.append((name, ref))
    assert not missing, missing
    assert HELD_BY


def test_no_number_without_a_test_or_a_named_run():
    unbacked = [(name, heading, ' '.join(block.split())[:100])
                for name, heading, block, _, backing, _ in classify() if backing == 'unbacked']
    assert not unbacked, f'{len(unbacked)} blocks: ' + '\n'.join(map(str, unbacked))
