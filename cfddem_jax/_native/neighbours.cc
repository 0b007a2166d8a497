// The neighbour-list rebuild of the soft-sphere DEM: an XLA FFI handler for the CPU (native.py).
//
// The dense (N, K) list of every j != i within `reach` (cutoff + skin), built from
// a cell list (counting sort by cell, then the 27 cells around each particle), empty slots = N.
// It replaces the rebuild of jax-md's Dense list, which sorts every candidate of every row.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <ffi::DataType D>
ffi::Error Neighbours(ffi::Buffer<D> x, ffi::ResultBuffer<ffi::S32> idx, ffi::ResultBuffer<ffi::S32> occupancy,
                      double reach, double size_x, double size_y, double size_z, int64_t periodic) {
  using T = ffi::NativeType<D>;
  const T* pos = x.typed_data();
  int32_t* out = idx->typed_data();
  int64_t n = x.dimensions()[0], k = idx->dimensions()[1];
  double size[3] = {size_x, size_y, size_z};
  bool per[3];
  int64_t nc[3];
  for (int a = 0; a < 3; ++a) {
    per[a] = (periodic >> a) & 1;
    nc[a] = std::max<int64_t>(1, static_cast<int64_t>(size[a] / reach));  // cells at least `reach` wide
  }
  while (nc[0] * nc[1] * nc[2] > std::max<int64_t>(27, 8 * n)) {  // a sparse system: fewer, larger cells
    int a = std::max_element(nc, nc + 3) - nc;
    nc[a] = std::max<int64_t>(1, nc[a] / 2);
  }
  std::vector<int64_t> cell(n), start(nc[0] * nc[1] * nc[2] + 1, 0), order(n);
  auto coord = [&](int64_t i, int a) {
    double u = static_cast<double>(pos[3 * i + a]) / size[a];
    if (per[a]) u -= std::floor(u);
    return std::min<int64_t>(nc[a] - 1, std::max<int64_t>(0, static_cast<int64_t>(u * nc[a])));
  };
  for (int64_t i = 0; i < n; ++i) {
    cell[i] = (coord(i, 0) * nc[1] + coord(i, 1)) * nc[2] + coord(i, 2);
    ++start[cell[i] + 1];
  }
  for (size_t c = 1; c < start.size(); ++c) start[c] += start[c - 1];
  std::vector<int64_t> fill(start.begin(), start.end() - 1);
  for (int64_t i = 0; i < n; ++i) order[fill[cell[i]]++] = i;
  T reach2 = T(reach * reach);
  int32_t most = 0;
  for (int64_t i = 0; i < n; ++i) {
    int64_t c[3] = {coord(i, 0), coord(i, 1), coord(i, 2)};
    // The distinct neighbouring cells along each axis (a periodic axis of < 3 cells wraps onto itself).
    int64_t near[3][3], count[3];
    for (int a = 0; a < 3; ++a) {
      count[a] = 0;
      for (int64_t o = -1; o <= 1; ++o) {
        int64_t q = c[a] + o;
        if (per[a]) q = ((q % nc[a]) + nc[a]) % nc[a];
        else if (q < 0 || q >= nc[a]) continue;
        bool seen = false;
        for (int64_t m = 0; m < count[a]; ++m) seen |= near[a][m] == q;
        if (!seen) near[a][count[a]++] = q;
      }
    }
    int32_t found = 0;
    int32_t* row = out + i * k;
    for (int64_t ua = 0; ua < count[0]; ++ua)
      for (int64_t ub = 0; ub < count[1]; ++ub)
        for (int64_t uc = 0; uc < count[2]; ++uc) {
          int64_t q = (near[0][ua] * nc[1] + near[1][ub]) * nc[2] + near[2][uc];
          for (int64_t m = start[q]; m < start[q + 1]; ++m) {
            int64_t j = order[m];
            if (j == i) continue;
            T d2 = 0;
            for (int a = 0; a < 3; ++a) {
              T d = pos[3 * j + a] - pos[3 * i + a];
              if (per[a]) d -= T(size[a]) * std::nearbyint(d / T(size[a]));
              d2 += d * d;
            }
            if (d2 < reach2) {
              if (found < k) row[found] = static_cast<int32_t>(j);
              ++found;
            }
          }
        }
    for (int64_t s = found; s < k; ++s) row[s] = static_cast<int32_t>(n);
    most = std::max(most, found);
  }
  *occupancy->typed_data() = most;
  return ffi::Error::Success();
}

}  // namespace

#define CFDDEM_NEIGHBOURS_BINDING(D)  \
  ffi::Ffi::Bind()  \
      .Arg<ffi::Buffer<D>>()  \
      .Ret<ffi::Buffer<ffi::S32>>()  \
      .Ret<ffi::Buffer<ffi::S32>>()  \
      .Attr<double>("reach")  \
      .Attr<double>("size_x")  \
      .Attr<double>("size_y")  \
      .Attr<double>("size_z")  \
      .Attr<int64_t>("periodic")

XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemNeighboursF32, Neighbours<ffi::F32>, CFDDEM_NEIGHBOURS_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemNeighboursF64, Neighbours<ffi::F64>, CFDDEM_NEIGHBOURS_BINDING(ffi::F64));
