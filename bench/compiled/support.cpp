// SPDX-License-Identifier: BSD-3-Clause
// Link clearance's support-point search (impact_qp/core/link_geometry.py, LinkGeometry.support)
// as a C++ extension, for bench/bench_compiled.py only: the measured alternative to numba.
// Same inputs and outputs as support_kernel in that bench.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

namespace nb = nanobind;

using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In3 = nb::ndarray<const double, nb::ndim<3>, nb::c_contig, nb::device::cpu>;
// Pinocchio's data.J and data.dJ are Eigen's column-major arrays: taken as they are, no copy.
using In2F = nb::ndarray<const double, nb::ndim<2>, nb::f_contig, nb::device::cpu>;
using Out1 = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out2 = nb::ndarray<double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;

static void cross(const double *a, const double *b, double *out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// placements: bodies x 4 x 4 (homogeneous), J and dJ: 6 x n, masks: bodies x n.
static void support(In3 points, In2 radius, In2 masks, In3 placements, In2F J, In2F dJ, In1 d,
                    In1 dq, Out1 advance, Out2 rows, Out1 drift) {
  const size_t m = points.shape(0), w = points.shape(1), n = dq.shape(0);
  const double *dd = d.data();
  for (size_t i = 0; i < m; ++i) {
    const double *H = placements.data() + 16 * i;
    double local[3], t[3] = {H[3], H[7], H[11]};
    for (int c = 0; c < 3; ++c)
      local[c] = H[c] * dd[0] + H[4 + c] * dd[1] + H[8 + c] * dd[2];   // Rᵀ d
    size_t best = 0;
    double top = -1e300;
    for (size_t k = 0; k < w; ++k) {
      const double *p = points.data() + 3 * (i * w + k);
      double r = p[0] * local[0] + p[1] * local[1] + p[2] * local[2] + radius(i, k);
      if (r > top) { top = r; best = k; }
    }
    advance(i) = t[0] * dd[0] + t[1] * dd[1] + t[2] * dd[2] + top;
    const double *pl = points.data() + 3 * (i * w + best);
    double P[3];
    for (int c = 0; c < 3; ++c)
      P[c] = H[4 * c] * pl[0] + H[4 * c + 1] * pl[1] + H[4 * c + 2] * pl[2] + t[c];
    double mo[12] = {0};
    for (size_t j = 0; j < n; ++j) {
      double s = masks(i, j) * dq(j);
      for (int c = 0; c < 6; ++c) { mo[c] += J(c, j) * s; mo[6 + c] += dJ(c, j) * s; }
    }
    double line[6] = {dd[0], dd[1], dd[2]};
    cross(P, dd, line + 3);
    for (size_t j = 0; j < n; ++j) {
      double s = 0.0;
      for (int c = 0; c < 6; ++c) s += line[c] * J(c, j);
      rows(i, j) = s * masks(i, j);
    }
    double wxP[3], pdot[3], wxd[3], acc = 0.0;
    cross(mo + 3, P, wxP);
    cross(mo + 3, dd, wxd);
    for (int c = 0; c < 3; ++c) pdot[c] = mo[c] + wxP[c];
    for (int c = 0; c < 6; ++c) acc += line[c] * mo[6 + c];
    drift(i) = acc - (pdot[0] * wxd[0] + pdot[1] * wxd[1] + pdot[2] * wxd[2]);
  }
}

NB_MODULE(support_ext, mod) { mod.def("support", &support); }
