# SPDX-License-Identifier: BSD-3-Clause
"""ament_python package impact_qp: core library, nodes, simulation bridge, config, launch."""

from glob import glob

from setuptools import setup

PACKAGE = 'impact_qp'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=['impact_qp', 'impact_qp.bag', 'impact_qp.core', 'impact_qp.nodes', 'impact_qp.plot',
              'impact_qp.study', 'impact_qp.viz', 'sim_bridge', 'sim_bridge.engines'],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml') + glob('config/*.json'))),
        ('share/' + PACKAGE + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='impact_qp developers',
    maintainer_email='impact-qp@example.org',
    description='Impact-aware task-space QP control with ROS 2 Jazzy (Wang & Kheddar, RSS 2019)',
    license='BSD-3-Clause',
    python_requires='>=3.11',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'controller = impact_qp.nodes.controller:main',
            'sim_bridge = sim_bridge.node:main',
            'recorder = impact_qp.nodes.recorder:main',
            'impact_qp = impact_qp.cli:main',
        ],
    },
)
