# SPDX-License-Identifier: BSD-3-Clause
"""The suite's tiers and its ROS domain.

``loop``: a test that starts node processes over DDS (the three-process loop, an experiment, a
node under test, a recorder, a study's ROS path, a colcon build). ``pytest --fast`` (or
``bash scripts/run.sh test --fast``) deselects them; the full suite stays the default. The
marker is set here from the module (and, for modules with both kinds, the test) so that a new
test of such a module is in the right tier without remembering to mark it; a test elsewhere that
starts processes marks itself with ``@pytest.mark.loop``.

The ROS domain of the whole run is leased before any test module is imported
(:func:`ros_helpers.isolate_domain`), so every process a test starts is on it and no other run
on this host (a study, a sweep, another pytest) shares it.
"""

import pytest
from ros_helpers import isolate_domain

# Modules whose every test starts node processes.
LOOP_MODULES = {
    'test_bad_config',        # each node started with a bad parameter (exits at once)
    'test_clean_stops',       # 100 SIGINT/SIGTERM stops per node
    'test_controller_node',   # the controller node under a probe
    'test_experiment',        # impact_qp experiment: bridge, controller and recorder
    'test_faults',            # processes killed and restarted
    'test_lockstep_faults',   # faults injected into the running loop
    'test_packaging',         # colcon build, installed executables, the launch file's nodes
    'test_params',            # parameter services of running nodes
    'test_recorder',          # the recorder node
    'test_sim_bridge_node',   # the bridge node
    'test_study_agreement',   # the study's ROS path
    'test_study_dask',        # a Dask cluster running experiments
    'test_sweep',             # impact_qp sweep (ROS runs)
}
# Tests of other modules that start node processes, by module and name.
LOOP_TESTS = {
    ('test_docs', 'test_readme_commands_run'),
}


def pytest_addoption(parser):
    parser.addoption('--fast', action='store_true', default=False,
                     help='deselect the tests that start node processes (marker "loop")')


def pytest_configure(config):
    isolate_domain()


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit('.', 1)[-1] if item.module else ''
        if module in LOOP_MODULES or (module, item.originalname) in LOOP_TESTS:
            item.add_marker(pytest.mark.loop)
    if not config.getoption('--fast'):
        return
    kept = [item for item in items if 'loop' not in item.keywords]
    deselected = [item for item in items if 'loop' in item.keywords]
    if deselected:
        config.hook.pytest_deselected(items=deselected)
        items[:] = kept
