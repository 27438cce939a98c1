# SPDX-License-Identifier: BSD-3-Clause
"""Compiled forms of one piece of the step, measured: link clearance's support-point search.

Run: PYTHONPATH=<numba, nanobind> .venv/bin/python bench/bench_compiled.py [--calls 20000]

The piece is LinkGeometry.support (core/link_geometry.py) on the UR5's 6 bodies (988 hull
vertices, padded to 6 × 310) at states of a moving closed loop. It runs in four forms over the
same inputs, alternated in one process, p50 / p99 per call:

- ``package``: LinkGeometry.support as the controller runs it (a numpy form when this bench
  was written and measured; since the step is compiled, the package's own numba kernel);
- ``numba``: ``support_kernel`` below, loops over bodies and points, under ``numba.njit``;
- ``python``: the same ``support_kernel`` with no JIT (what ``NUMBA_DISABLE_JIT=1`` runs);
- ``glue``: the Python glue below alone (the kernel a no-op);
- ``c++``: bench/compiled/support.cpp, the same loops as a nanobind extension, built here by
  CMake (needs cmake, a C++ compiler and the nanobind package).

Each kernel form includes the same Python glue: the 6 joint placements read from Pinocchio's
data into one array (they are Python objects: no compiled form avoids that read unless it is
given Pinocchio's Data itself). The forms' outputs must agree to 1e-12. Also printed: numba's
first-call compile time with its cache cold, and the time to load it from a warm cache in a
fresh process; the C++ build time.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController

HERE = Path(__file__).resolve().parent


def support_kernel(points, radius, masks, placements, J, dJ, d, dq, advance, rows, drift):
    """LinkGeometry.support's arithmetic as loops (one body at a time), into the outputs.

    points (m×w×3) and radius (m×w) per body in its joint frame, masks (m×n) the joints that
    move each body, placements (m×4×4) the joints' world placements, J and dJ (6×n) the
    world-frame joint Jacobians and their time variation, d = −n.
    """
    m, w, n = points.shape[0], points.shape[1], dq.shape[0]
    for i in range(m):
        H = placements[i]
        lx = H[0, 0] * d[0] + H[1, 0] * d[1] + H[2, 0] * d[2]       # Rᵀ d
        ly = H[0, 1] * d[0] + H[1, 1] * d[1] + H[2, 1] * d[2]
        lz = H[0, 2] * d[0] + H[1, 2] * d[1] + H[2, 2] * d[2]
        best, top = 0, -1e300
        for k in range(w):
            r = points[i, k, 0] * lx + points[i, k, 1] * ly + points[i, k, 2] * lz + radius[i, k]
            if r > top:
                top, best = r, k
        advance[i] = H[0, 3] * d[0] + H[1, 3] * d[1] + H[2, 3] * d[2] + top
        p0, p1, p2 = points[i, best, 0], points[i, best, 1], points[i, best, 2]
        px = H[0, 0] * p0 + H[0, 1] * p1 + H[0, 2] * p2 + H[0, 3]
        py = H[1, 0] * p0 + H[1, 1] * p1 + H[1, 2] * p2 + H[1, 3]
        pz = H[2, 0] * p0 + H[2, 1] * p1 + H[2, 2] * p2 + H[2, 3]
        mo = np.zeros(12)
        for j in range(n):
            s = masks[i, j] * dq[j]
            for c in range(6):
                mo[c] += J[c, j] * s
                mo[6 + c] += dJ[c, j] * s
        # line = [d; P × d]
        l3 = py * d[2] - pz * d[1]
        l4 = pz * d[0] - px * d[2]
        l5 = px * d[1] - py * d[0]
        for j in range(n):
            rows[i, j] = (d[0] * J[0, j] + d[1] * J[1, j] + d[2] * J[2, j] + l3 * J[3, j]
                          + l4 * J[4, j] + l5 * J[5, j]) * masks[i, j]
        wx, wy, wz = mo[3], mo[4], mo[5]
        vx = mo[0] + wy * pz - wz * py                               # ṗ = v₀ + ω × P
        vy = mo[1] + wz * px - wx * pz
        vz = mo[2] + wx * py - wy * px
        cx = wy * d[2] - wz * d[1]                                   # ω × d
        cy = wz * d[0] - wx * d[2]
        cz = wx * d[1] - wy * d[0]
        drift[i] = (d[0] * mo[6] + d[1] * mo[7] + d[2] * mo[8] + l3 * mo[9] + l4 * mo[10]
                    + l5 * mo[11]) - (vx * cx + vy * cy + vz * cz)


class Glue:
    """The Python side every kernel form shares: the placements read, the outputs kept."""

    def __init__(self, ctl: ImpactController, kernel) -> None:
        geo = ctl.link_geometry
        geo._prepare(ctl.model.model)
        self.geo, self.kernel = geo, kernel
        self.joints = list(geo._joints)
        m, n = len(self.joints), ctl.n
        self.placements = np.empty((m, 4, 4))
        self.advance, self.rows, self.drift = np.empty(m), np.empty((m, n)), np.empty(m)

    def __call__(self, data, d, dq):
        oMi, H = data.oMi, self.placements
        for i, j in enumerate(self.joints):
            H[i] = oMi[j].homogeneous
        self.kernel(self.geo._points, self.geo._radius, self.geo._masks, H, data.J, data.dJ,
                    d, dq, self.advance, self.rows, self.drift)
        return self.advance, self.rows, self.drift


def states(ctl, count):
    """(q, q̇) of a closed loop on the controller's own q̈, restarted every 400 steps."""
    q, dq, out = ctl.model.neutral(), np.zeros(ctl.n), []
    for k in range(count):
        res = ctl.step(k * 0.005, q, dq)
        out.append((q.copy(), dq.copy()))
        dq = dq + res.ddq * 0.005
        q = q + dq * 0.005
        if k % 400 == 399:
            q, dq = ctl.model.neutral(), np.zeros(ctl.n)
            ctl.reset()
    return out


def build_cpp():
    """The nanobind extension, built in a temporary folder; (module, seconds) or (None, why)."""
    try:
        import nanobind
    except ImportError:
        return None, 'nanobind is not installed'
    build = Path(tempfile.mkdtemp(prefix='support_ext_'))
    (build / 'CMakeLists.txt').write_text(
        'cmake_minimum_required(VERSION 3.15)\nproject(support_ext LANGUAGES CXX)\n'
        'find_package(Python 3.8 COMPONENTS Interpreter Development.Module REQUIRED)\n'
        'find_package(nanobind CONFIG REQUIRED)\n'
        f'nanobind_add_module(support_ext NOMINSIZE {HERE / "compiled" / "support.cpp"})\n')
    t0 = time.perf_counter()
    for cmd in (['cmake', '-S', str(build), '-B', str(build / 'b'), '-DCMAKE_BUILD_TYPE=Release',
                 f'-DPython_EXECUTABLE={sys.executable}',
                 f'-Dnanobind_DIR={nanobind.cmake_dir()}'],
                ['cmake', '--build', str(build / 'b')]):
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            return None, f'{cmd[:2]} failed: {res.stderr.strip()[-300:]}'
    sys.path.insert(0, str(build / 'b'))
    import support_ext
    return support_ext, time.perf_counter() - t0


def numba_load_time(cache_dir: str):
    """(import numba, load the cached kernel and call it once) in a fresh process [s]."""
    code = (f'import sys; sys.path.insert(0, {str(HERE)!r}); import time; import numpy as np; '
            'import bench_compiled as b; t0 = time.perf_counter(); import numba; '
            't1 = time.perf_counter(); k = numba.njit(cache=True)(b.support_kernel); '
            'm, w, n = 6, 310, 6; o = (np.empty(m), np.empty((m, n)), np.empty(m)); '
            'k(np.zeros((m, w, 3)), np.zeros((m, w)), np.zeros((m, n)), np.zeros((m, 4, 4)), '
            "np.zeros((6, n), order='F'), np.zeros((6, n), order='F'), np.zeros(3), "
            'np.zeros(n), *o); '
            'print(t1 - t0, time.perf_counter() - t1)')
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        return float('nan'), float('nan')
    return tuple(float(v) for v in res.stdout.split()[-2:])


def pct(values, p):
    return float(np.percentile(np.asarray(values) * 1e6, p))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--calls', type=int, default=20000, help='calls per form')
    parser.add_argument('--states', type=int, default=400)
    args = parser.parse_args()
    ctl = ImpactController(ControllerConfig(robot='ur5'))
    model, data, geo = ctl.model.model, ctl.model.data, ctl.link_geometry
    d = -np.asarray(ctl.normal, dtype=float)
    samples = states(ctl, args.states)
    forms = {'package': lambda: (lambda data, d, dq: _package(geo, model, data, d, dq))}
    forms['glue'] = lambda: Glue(ctl, lambda *args: None)      # the placements read alone
    forms['python'] = lambda: Glue(ctl, support_kernel)
    notes = []
    cache = tempfile.mkdtemp(prefix='numba_cache_')
    os.environ['NUMBA_CACHE_DIR'] = cache          # read by numba at its import
    try:
        import numba
        # The kernel of the module bench_compiled, not of __main__: numba's cache is keyed by
        # the function's module, and the fresh process below imports that module.
        sys.path.insert(0, str(HERE))
        from bench_compiled import support_kernel as kernel
        jitted = numba.njit(cache=True)(kernel)
        glue = Glue(ctl, jitted)
        t0 = time.perf_counter()
        q, dq = samples[0]
        ctl.model.update(q, dq, checked=True)
        glue(data, d, dq)
        compile_s = time.perf_counter() - t0
        load = numba_load_time(cache)
        notes.append(f'numba {numba.__version__}: first call (compile, cold cache) '
                     f'{compile_s:.2f} s; in a fresh process: import numba {load[0]:.2f} s, '
                     f'kernel from the warm cache and one call {load[1]:.2f} s')
        forms['numba'] = lambda: glue
    except ImportError:
        notes.append('numba: not installed')
    ext, built = build_cpp()
    if ext is None:
        notes.append(f'c++: not built ({built})')
    else:
        notes.append(f'c++ (nanobind): built in {built:.1f} s')
        forms['c++'] = lambda: Glue(ctl, ext.support)
    fns = {name: make() for name, make in forms.items()}
    # Agreement, on every sampled state.
    worst = dict.fromkeys(fns, 0.0)
    for q, dq in samples:
        ctl.model.update(q, dq, checked=True)
        ref = _package(geo, model, data, d, dq)
        for name, fn in fns.items():
            if name == 'glue':
                continue
            got = fn(data, d, dq)
            for a, b in zip(got, ref):
                err = float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b))))
                worst[name] = max(worst[name], err)
    # Timing: the forms alternated in blocks over the same states.
    times = {name: [] for name in fns}
    clock = time.perf_counter
    blocks = max(1, args.calls // len(samples))
    for b in range(blocks):
        for name, fn in fns.items():
            if name == 'python' and b % 20:
                continue                 # the plain-Python loops take milliseconds a call
            for q, dq in samples:
                ctl.model.update(q, dq, checked=True)
                t0 = clock()
                fn(data, d, dq)
                times[name].append(clock() - t0)
    for note in notes:
        print(note)
    base = pct(times['package'], 50)
    print('support-point search, UR5, µs per call p50 / p99 (ratio to the package form at '
          'p50), max relative difference to it:')
    for name, vals in times.items():
        diff = 'n/a' if name == 'glue' else f'{worst[name]:.1e}'
        print(f'  {name:<7} {pct(vals, 50):9.2f} / {pct(vals, 99):9.2f}  '
              f'({pct(vals, 50) / base:6.3f})  {diff}')


def _package(geo, model, data, d, dq):
    sup = geo.support(model, data, -d, None, dq)
    return sup.advance, sup.rows, sup.drift


if __name__ == '__main__':
    main()
