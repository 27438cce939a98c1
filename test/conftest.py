# SPDX-License-Identifier: BSD-3-Clause
"""The suite's tiers and its ROS domain.

``loop``: a test that starts node processes over DDS (the three-process loop, an experiment, a
node under test, a recorder, a study's ROS path, a colcon build). ``pytest --fast`` (or
``bash scripts/run.sh test --fast``) deselects them; the full suite stays the default. The
marker is set here: from the module (LOOP_MODULES), from the test (LOOP_TESTS), and for any test
whose code, or a helper of its module it calls, runs ``impact_qp experiment`` as a subprocess or
``ros_helpers.node_process``, so that a new test is in the right tier without remembering to
mark it. A test that starts processes some other way marks itself with ``@pytest.mark.loop``.

The ROS domain of the whole run is leased before any test module is imported
(:func:`ros_helpers.isolate_domain`), so every process a test starts is on it and no other run
on this host (a study, a sweep, another pytest) shares it.
"""

import inspect
import re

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
# Tests of other modules that start node processes, by module and name ...
LOOP_TESTS = {
    ('test_docs', 'test_readme_commands_run'),
}
# ... or because their code (or a helper of their module it calls) runs an experiment or a node
# process: `impact_qp experiment` as a subprocess, or ros_helpers.node_process.
_STARTS_NODES = re.compile(r"'impact_qp\.cli',\s*'experiment'|\bnode_process\(")


def _starts_nodes(item) -> bool:
    try:
        source = inspect.getsource(item.function)
    except (OSError, TypeError):
        return False
    if _STARTS_NODES.search(source):
        return True
    module = item.module
    called = set(re.findall(r'\b(_?[a-z][a-z0-9_]*)\(', source))
    for name in called:          # one level of the module's own helpers (a _run(...), say)
        helper = getattr(module, name, None)
        if inspect.isfunction(helper) and helper.__module__ == module.__name__:
            try:
                if _STARTS_NODES.search(inspect.getsource(helper)):
                    return True
            except (OSError, TypeError):
                continue
    return False


def pytest_addoption(parser):
    """``--fast``: the tier without node processes."""
    parser.addoption('--fast', action='store_true', default=False,
                     help='deselect the tests that start node processes (marker "loop")')


def pytest_configure(config):
    """Lease the run's ROS domain before any test module is imported."""
    isolate_domain()


def pytest_collection_modifyitems(config, items):
    """Mark the tests that start node processes; with ``--fast``, deselect them."""
    for item in items:
        module = item.module.__name__.rsplit('.', 1)[-1] if item.module else ''
        if (module in LOOP_MODULES or (module, item.originalname) in LOOP_TESTS or
                _starts_nodes(item)):
            item.add_marker(pytest.mark.loop)
    if not config.getoption('--fast'):
        return
    kept = [item for item in items if 'loop' not in item.keywords]
    deselected = [item for item in items if 'loop' in item.keywords]
    if deselected:
        config.hook.pytest_deselected(items=deselected)
        items[:] = kept
