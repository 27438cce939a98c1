# SPDX-License-Identifier: BSD-3-Clause
"""The study's direct path agrees with its ROS path: for the same seed and drawn parameters,
5 samples of stabilization with model errors and sensor noise give the same first-contact
velocity, whole-arm impulsive-torque ratio and forces within 1 %.

The ROS path is one ``impact_qp experiment`` per sample (bridge, controller and recorder over
DDS, the bag recorded for the force); the direct path runs the same controller and world in
one process. Both are run through the study itself, on a LocalCluster of 2 workers.
"""

import csv
from pathlib import Path

import pytest

from impact_qp.study.runner import run_study

SAMPLES = 5
UNCERTAINTY = """\
parameters:
  wall_distance: {dist: uniform, low: 0.05, high: 0.12}
  link_mass_error: {dist: uniform, low: -0.05, high: 0.05}
  link_com_error: {dist: uniform, low: -0.1, high: 0.1}
  restitution: {dist: uniform, low: 0.7, high: 0.9}
  wall_tilt_deg: {dist: uniform, low: 0.0, high: 3.0}
  wrench_noise_std: {dist: uniform, low: 0.0, high: 0.3}
  joint_velocity_noise_std: {dist: uniform, low: 0.0, high: 0.002}
"""
FIGURES = ('first_contact_velocity_mps', 'safety_ratio', 'first_impact_average_force_N',
           'post_impact_force_mean_N')


def _rows(out):
    with open(Path(out) / 'study.csv') as fh:
        return {int(r['sample']): r for r in csv.DictReader(fh)}


def test_direct_and_ros_paths_agree_within_one_percent(tmp_path):
    path = tmp_path / 'uncertainty.yaml'
    path.write_text(UNCERTAINTY)
    runs = {}
    for which in ('direct', 'ros'):
        run_study('stabilization', ['impact-aware'], SAMPLES, str(path),
                  str(tmp_path / which), seed=11, path=which, duration=2.5, workers=2,
                  plots=False, timeout_s=300)
        runs[which] = _rows(tmp_path / which)
    for i in range(SAMPLES):
        direct, ros = runs['direct'][i], runs['ros'][i]
        assert direct['status'] == ros['status'] == 'ok', (direct, ros)
        assert direct['path'] == 'direct' and ros['path'] == 'ros'
        for name in ('link_mass_error', 'wrench_noise_std', 'noise_seed'):
            assert direct[name] == ros[name]
        for name in FIGURES:
            assert float(direct[name]) > 0, (i, name)
            assert float(ros[name]) == pytest.approx(float(direct[name]), rel=0.01), (i, name)
        assert direct['impact_count'] == ros['impact_count']
        assert direct['qp_failures'] == ros['qp_failures'] == '0'
