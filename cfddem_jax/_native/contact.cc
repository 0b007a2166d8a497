// Contact forces of the soft-sphere DEM in one pass per particle, and the neighbour-list rebuild:
// XLA FFI handlers for the CPU.
//
// It computes what dem.pair_forces + dem.wall_forces compute (the same laws, the same edge cases,
// the same slot layout of the histories, equal to round-off), but as one loop over the particles
// and their neighbour slots, so the per-contact intermediates stay in registers instead of going
// through memory as (N, K) arrays between some 300 XLA kernels, and each pair of the (full) list
// is evaluated once, not twice. dem.py holds the reference
// formulas and the documentation; native.py compiles this file, registers the handler and
// falls back to the JAX version when it cannot (and always under differentiation).
//
// Inputs:  position, velocity, omega (N, 3); radius, mass (N); history (N, K, 3);
//          wall_history (N, A, 3); idx (N, K) int32, jax-md's dense list (idx >= N: empty).
// Outputs: force, torque (N, 3); new history (N, K, 3); new wall_history (N, A, 3).
// Attributes: see the Bind() at the end; lengths in m, times in s, SI throughout.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <atomic>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <class T>
struct V3 {
  T x, y, z;
};

template <class T> inline V3<T> operator+(V3<T> a, V3<T> b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
template <class T> inline V3<T> operator-(V3<T> a, V3<T> b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
template <class T> inline V3<T> operator*(T s, V3<T> a) { return {s * a.x, s * a.y, s * a.z}; }
template <class T> inline T dot(V3<T> a, V3<T> b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
template <class T> inline V3<T> cross(V3<T> a, V3<T> b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
template <class T> inline T norm(V3<T> a) {
  T s = dot(a, a);
  return s > T(0) ? std::sqrt(s) : T(0);
}
template <class T> inline V3<T> load(const T* p) { return {p[0], p[1], p[2]}; }
template <class T> inline void store(T* p, V3<T> a) { p[0] = a.x; p[1] = a.y; p[2] = a.z; }

template <class T>
struct Law {
  bool hertz;
  T k_n, k_t, damp, e_star, g_star, dt, gt_per_gn;
};

// dem._tangent_update: rotate the history into the tangent plane (keeping its length), add v_t dt.
template <class T>
inline V3<T> tangent_update(V3<T> xi, V3<T> n, V3<T> v_t, T dt) {
  V3<T> proj = xi - dot(xi, n) * n;
  T proj2 = dot(proj, proj);
  V3<T> rot = proj2 > T(0) ? std::sqrt(dot(xi, xi) / proj2) * proj : V3<T>{0, 0, 0};
  return rot + dt * v_t;
}

// dem._pair_law: returns the normal force magnitude (repulsive > 0, acting along -n); writes the
// tangential force and the new history (xi holds the rotated, incremented history on entry).
template <class T>
inline T pair_law(const Law<T>& c, T overlap, T v_n, V3<T> v_t, V3<T>& xi, T m_eff, T r_eff, T mu, V3<T>& f_t) {
  if (!(overlap > T(0))) {
    f_t = {0, 0, 0};
    xi = {0, 0, 0};
    return T(0);
  }
  T d = overlap, k_t, g_n, f_n;
  if (c.hertz) {
    T root = std::sqrt(r_eff * d);
    k_t = T(8) * c.g_star * root;
    g_n = c.damp * std::sqrt(T(2) * c.e_star * root * m_eff);  // S_n = 2 E* root
    f_n = T(4) / T(3) * c.e_star * root * d + g_n * v_n;
  } else {
    k_t = c.k_t;
    g_n = T(2) * c.damp * std::sqrt(m_eff * c.k_n);
    f_n = c.k_n * d + g_n * v_n;
  }
  T g_t = c.gt_per_gn * g_n;  // sqrt(S_t / S_n) (hertz) or sqrt(k_t / k_n) (linear): a constant
  f_t = T(-1) * (k_t * xi + g_t * v_t);
  T ft2 = dot(f_t, f_t);
  T limit = mu * std::fabs(f_n);
  if (ft2 > limit * limit) {
    f_t = (limit / std::sqrt(ft2)) * f_t;
    T k_safe = k_t > T(0) ? k_t : T(1);
    xi = (T(-1) / k_safe) * (f_t + g_t * v_t);
  }
  return f_n;
}

template <class T>
struct Problem {
  const T *x, *v, *w, *radius, *mass, *hist, *whist;
  const int32_t* idx;
  T *force, *torque, *hist_out, *whist_out;
  int64_t n, k, a;
  Law<T> law;
  T mu, mu_wall;
  T size[3];
  bool periodic[3];
  int axes[3];  // the bounded axes, in order (wall_history's slots)
};

// The slot of i in row j, or -1.
template <class T>
inline int64_t slot_of(const Problem<T>& p, int64_t j, int64_t i) {
  for (int64_t s = 0; s < p.k; ++s)
    if (p.idx[j * p.k + s] == i) return j * p.k + s;
  return -1;
}

// Rows [begin, end). Each pair is evaluated once, by the row of its smaller index, which writes
// both histories (j's is -xi: the law is antisymmetric in i and j) and adds the reaction to j.
// Forces and torques accumulate into this thread's f, t (N, 3); all outputs start zeroed.
//
// This relies on the list being symmetric for every touching pair, which both builds guarantee:
// each holds all pairs within cutoff + skin, so a pair the list has in one row only is at the
// edge of the skin, far from touching (it would need a rebuild first). An overflowing list is
// cut, not symmetric, but its results are thrown away (step.advance_chunk redoes the chunk).
template <class T>
void rows(const Problem<T>& p, int64_t begin, int64_t end, T* f_acc, T* t_acc) {
  for (int64_t i = begin; i < end; ++i) {
    V3<T> x_i = load(p.x + 3 * i), v_i = load(p.v + 3 * i), w_i = load(p.w + 3 * i);
    T r_i = p.radius[i], m_i = p.mass[i];
    V3<T> f = {0, 0, 0}, tq = {0, 0, 0};
    for (int64_t s = 0; s < p.k; ++s) {
      int64_t slot = i * p.k + s;
      int64_t j = p.idx[slot];
      if (!(j > i && j < p.n)) continue;  // an empty slot, or a pair that row j does
      V3<T> dr = load(p.x + 3 * j) - x_i;  // from i to j
      T* drc[3] = {&dr.x, &dr.y, &dr.z};
      for (int ax = 0; ax < 3; ++ax)  // minimum image on periodic axes
        if (p.periodic[ax]) *drc[ax] -= p.size[ax] * std::nearbyint(*drc[ax] / p.size[ax]);
      T dist2 = dot(dr, dr);
      T dist = dist2 > T(0) ? std::sqrt(dist2) : T(0);
      T r_j = p.radius[j];
      T overlap = r_i + r_j - dist;
      // A pair apart has no force and a zero history (the JAX version's masks): most slots stop here.
      if (!(dist2 > T(0)) || !(overlap > T(0))) continue;
      V3<T> n = (T(1) / dist) * dr;
      T m_j = p.mass[j];
      T half = T(0.5) * overlap;
      V3<T> a_i = (r_i - half) * n, a_j = -(r_j - half) * n;
      V3<T> v_rel = (v_i + cross(w_i, a_i)) - (load(p.v + 3 * j) + cross(load(p.w + 3 * j), a_j));
      T v_n = dot(v_rel, n);
      V3<T> v_t = v_rel - v_n * n;
      V3<T> xi = tangent_update(load(p.hist + 3 * slot), n, v_t, p.law.dt);
      V3<T> f_t;
      T f_n = pair_law(p.law, overlap, v_n, v_t, xi, m_i * m_j / (m_i + m_j), r_i * r_j / (r_i + r_j), p.mu, f_t);
      V3<T> f_ij = f_t - f_n * n;
      store(p.hist_out + 3 * slot, xi);
      f = f + f_ij;
      tq = tq + cross(a_i, f_t);
      int64_t back = slot_of(p, j, i);
      if (back >= 0) {
        store(p.hist_out + 3 * back, T(-1) * xi);
        store(f_acc + 3 * j, load(f_acc + 3 * j) - f_ij);
        store(t_acc + 3 * j, load(t_acc + 3 * j) + (r_j - half) * cross(n, f_t));
      }
    }
    const T* x_c[3] = {&x_i.x, &x_i.y, &x_i.z};
    for (int64_t s = 0; s < p.a; ++s) {  // dem.wall_forces: the nearer wall of each bounded axis
      int ax = p.axes[s];
      int64_t slot = i * p.a + s;
      bool high = *x_c[ax] > T(0.5) * p.size[ax];
      T gap = high ? p.size[ax] - *x_c[ax] : *x_c[ax];
      V3<T> n = {0, 0, 0};
      T* nc[3] = {&n.x, &n.y, &n.z};
      *nc[ax] = high ? T(1) : T(-1);
      T overlap = r_i - gap;
      if (!(overlap > T(0))) {  // not touching: no force, a zero history
        store(p.whist_out + 3 * slot, V3<T>{0, 0, 0});
        continue;
      }
      T lever = r_i - T(0.5) * overlap;
      V3<T> v_rel = v_i + lever * cross(w_i, n);
      T v_n = dot(v_rel, n);
      V3<T> v_t = v_rel - v_n * n;
      V3<T> xi = tangent_update(load(p.whist + 3 * slot), n, v_t, p.law.dt);
      V3<T> f_t;
      T f_n = pair_law(p.law, overlap, v_n, v_t, xi, m_i, r_i, p.mu_wall, f_t);
      store(p.whist_out + 3 * slot, xi);
      f = f + (f_t - f_n * n);
      tq = tq + lever * cross(n, f_t);
    }
    store(f_acc + 3 * i, load(f_acc + 3 * i) + f);
    store(t_acc + 3 * i, load(t_acc + 3 * i) + tq);
  }
}

constexpr int64_t kBlock = 512;  // rows per block, handed out one at a time (balance)

// The participants of one call: blocks of rows are taken from a shared counter by the calling
// thread and by helpers that XLA's own intra-op pool runs (its threads are the ones idle-spinning
// between XLA's kernels: std::threads of our own had to compete with them for the cores).
// Reactions land on rows of other participants, so each helper sums into an array of its own,
// added up by the caller. A helper that starts after the rows are gone touches nothing.
template <class T>
struct Work {
  Problem<T> p;
  int64_t n_blocks = 0;
  std::atomic<int64_t> next{0}, active{0}, helpers{0};
  T* sums = nullptr;  // (max helpers, 6 N)
};

template <class T>
void help(Work<T>& w) {
  w.active.fetch_add(1);
  T* acc = nullptr;
  for (int64_t b; (b = w.next.fetch_add(1)) < w.n_blocks;) {
    if (!acc) {
      acc = w.sums + 6 * w.p.n * w.helpers.fetch_add(1);
      std::fill(acc, acc + 6 * w.p.n, T(0));
    }
    rows(w.p, b * kBlock, std::min(w.p.n, (b + 1) * kBlock), acc, acc + 3 * w.p.n);
  }
  w.active.fetch_sub(1);
}

template <class T>
void contact_rows(const Problem<T>& p, int64_t n_threads, ffi::ThreadPool* pool) {
  std::fill(p.force, p.force + 3 * p.n, T(0));
  std::fill(p.torque, p.torque + 3 * p.n, T(0));
  std::fill(p.hist_out, p.hist_out + 3 * p.n * p.k, T(0));
  // Helpers only pay for themselves on large systems.
  int64_t n_helpers = pool ? std::max<int64_t>(0, std::min({n_threads, pool->num_threads(), p.n / 4096}) - 1) : 0;
  if (n_helpers == 0) {
    rows(p, 0, p.n, p.force, p.torque);
    return;
  }
  // The helpers' sums live in a buffer kept between calls (fresh pages cost more than the work).
  static std::mutex lock;
  static std::vector<T> kept;
  std::lock_guard<std::mutex> hold(lock);
  kept.resize(std::max<size_t>(kept.size(), 6 * p.n * n_helpers));
  auto w = std::make_shared<Work<T>>();
  w->p = p;
  w->n_blocks = (p.n + kBlock - 1) / kBlock;
  w->sums = kept.data();
  for (int64_t h = 0; h < n_helpers; ++h) pool->Schedule([w] { help(*w); });
  for (int64_t b; (b = w->next.fetch_add(1)) < w->n_blocks;)
    rows(p, b * kBlock, std::min(p.n, (b + 1) * kBlock), p.force, p.torque);
  while (w->active.load() > 0) std::this_thread::yield();
  for (int64_t h = 0; h < w->helpers.load(); ++h) {
    const T* acc = w->sums + 6 * p.n * h;
    for (int64_t e = 0; e < 3 * p.n; ++e) {
      p.force[e] += acc[e];
      p.torque[e] += acc[3 * p.n + e];
    }
  }
}

template <ffi::DataType D>
ffi::Error Contact(ffi::Buffer<D> x, ffi::Buffer<D> v, ffi::Buffer<D> w, ffi::Buffer<D> radius,
                   ffi::Buffer<D> mass, ffi::Buffer<D> hist, ffi::Buffer<D> whist, ffi::Buffer<ffi::S32> idx,
                   ffi::ResultBuffer<D> force, ffi::ResultBuffer<D> torque, ffi::ResultBuffer<D> hist_out,
                   ffi::ResultBuffer<D> whist_out, int64_t hertz, double k_n, double k_t, double damp,
                   double e_star, double g_star, double dt, double friction, double wall_friction, double size_x,
                   double size_y, double size_z, int64_t periodic, int64_t threads, ffi::ThreadPool pool) {
  using T = ffi::NativeType<D>;
  auto dims = hist.dimensions();
  auto wdims = whist.dimensions();
  if (x.dimensions().size() != 2 || dims.size() != 3 || wdims.size() != 3)
    return ffi::Error::InvalidArgument("contact: expected position (N, 3), history (N, K, 3), wall_history (N, A, 3)");
  Problem<T> p;
  p.x = x.typed_data();
  p.v = v.typed_data();
  p.w = w.typed_data();
  p.radius = radius.typed_data();
  p.mass = mass.typed_data();
  p.hist = hist.typed_data();
  p.whist = whist.typed_data();
  p.idx = idx.typed_data();
  p.force = force->typed_data();
  p.torque = torque->typed_data();
  p.hist_out = hist_out->typed_data();
  p.whist_out = whist_out->typed_data();
  p.n = x.dimensions()[0];
  p.k = dims[1];
  p.a = wdims[1];
  double gt_per_gn = hertz ? std::sqrt(4.0 * g_star / e_star) : std::sqrt(k_t / k_n);
  p.law = {hertz != 0, T(k_n), T(k_t), T(damp), T(e_star), T(g_star), T(dt), T(gt_per_gn)};
  p.mu = T(friction);
  p.mu_wall = T(wall_friction);
  p.size[0] = T(size_x);
  p.size[1] = T(size_y);
  p.size[2] = T(size_z);
  int a = 0;
  for (int ax = 0; ax < 3; ++ax) {
    p.periodic[ax] = (periodic >> ax) & 1;
    if (!p.periodic[ax]) p.axes[a++] = ax;
  }
  if (a != p.a) return ffi::Error::InvalidArgument("contact: wall_history needs one slot per bounded axis");
  contact_rows(p, threads, &pool);
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------
// Neighbour list: the dense (N, K) list of every j != i within `reach` (cutoff + skin), built from
// a cell list (counting sort by cell, then the 27 cells around each particle), empty slots = N.
// It replaces the rebuild of jax-md's Dense list, which sorts every candidate of every row.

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

// The handler's signature, in the order of Contact's parameters, spelled out once for both precisions.
#define CFDDEM_CONTACT_BINDING(D)  \
  ffi::Ffi::Bind()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<ffi::S32>>()  \
      .Ret<ffi::Buffer<D>>()  \
      .Ret<ffi::Buffer<D>>()  \
      .Ret<ffi::Buffer<D>>()  \
      .Ret<ffi::Buffer<D>>()  \
      .Attr<int64_t>("hertz")  \
      .Attr<double>("k_n")  \
      .Attr<double>("k_t")  \
      .Attr<double>("damp")  \
      .Attr<double>("e_star")  \
      .Attr<double>("g_star")  \
      .Attr<double>("dt")  \
      .Attr<double>("friction")  \
      .Attr<double>("wall_friction")  \
      .Attr<double>("size_x")  \
      .Attr<double>("size_y")  \
      .Attr<double>("size_z")  \
      .Attr<int64_t>("periodic")  \
      .Attr<int64_t>("threads")  \
      .Ctx<ffi::ThreadPool>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemContactF32, Contact<ffi::F32>, CFDDEM_CONTACT_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemContactF64, Contact<ffi::F64>, CFDDEM_CONTACT_BINDING(ffi::F64));
