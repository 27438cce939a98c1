# SPDX-License-Identifier: BSD-3-Clause
"""Monte-Carlo studies under simulator-side model error, run on Dask (``impact_qp study``).

Modules: :mod:`.distributions` (the distributions file and the draws), :mod:`.samples` (one
run, direct or through ROS, and its row), :mod:`.engine` (Dask), :mod:`.stats`,
:mod:`.plots` and :mod:`.runner` (the study itself). docs/study.md says how to use it.
"""
