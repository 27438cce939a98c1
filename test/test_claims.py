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


def test_the_default_set_is_the_one_study_md_states():
    """docs/study.md's default set is config/uncertainty.yaml's, value for value."""
    import yaml

    from impact_qp.core.config import ControllerConfig
    p = yaml.safe_load((ROOT / 'config' / 'uncertainty.yaml').read_text())['parameters']

    def g(value):
        return f'{value:.0e}'.replace('e-0', 'e-') if 0 < abs(value) < 1e-2 else f'{value:g}'

    def u(name):
        return f'U({g(p[name]["low"])}, {g(p[name]["high"])})'

    def pm(name):
        assert p[name]['low'] == -p[name]['high']
        return f'±{100 * p[name]["high"]:g} %'

    text = ' '.join((ROOT / 'docs' / 'study.md').read_text().split())
    stated = (f'wall distance {u("wall_distance")} m; masses {pm("link_mass_error")}, '
              f'inertias {pm("link_inertia_error")}, CoM offsets {pm("link_com_error")}; '
              f'restitution {u("restitution")}; friction U(0.4, 1.0); wall tilt '
              f'{u("wall_tilt_deg")}° in any direction; force noise std '
              f'{u("wrench_noise_std")} N and bias N({p["wrench_bias"]["mean"]:g}, '
              f'{p["wrench_bias"]["std"]:g}) N; joint noise std '
              f'{u("joint_position_noise_std")} rad and {u("joint_velocity_noise_std")} rad/s; '
              f'a delay of {p["control_delay_steps"]["low"]} or '
              f'{p["control_delay_steps"]["high"]} control period '
              f'({1000 / ControllerConfig().control_rate_hz:g} ms)')
    assert p['friction'] == {'dist': 'uniform', 'low': 0.4, 'high': 1.0}
    assert stated in text, stated
