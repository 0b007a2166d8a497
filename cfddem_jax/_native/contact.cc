// Contact forces of the soft-sphere DEM, and their reverse-mode derivative: XLA FFI handlers for
// the CPU (native.py compiles this file and registers them).
//
// They compute what dem.pair_forces + dem.wall_forces compute (the same laws, the same edge cases,
// the same slot layout of the histories, equal to round-off), but as one loop over the particles
// and their neighbour slots, so the per-contact intermediates stay in registers instead of going
// through memory as (N, K) arrays between some 300 XLA kernels, and each pair of the (full) list
// is evaluated once, not twice. dem.py holds the definitions and the documentation; law.h the
// law for one contact and its derivative.
//
// Forward.  Inputs: position, velocity, omega (N, 3); radius, mass (N); history (N, K, 3);
//   wall_history (N, A, 3), a slot per plane-wall axis; idx (N, K) int32, the dense neighbour list, each row's partners first
//   and then its empty slots (idx >= N), whose histories hold zero; the law's
//   constants (7: k_n, k_t, damping factor, E*, G*, friction, wall friction), an input so that new
//   constants need no new compilation.
//   Outputs: force, torque (N, 3); new history (N, K, 3); new wall_history (N, A, 3). The histories
//   may share their inputs' buffers (native.py aliases them).
// Backward. The same inputs, then the cotangents of the four outputs; returns the cotangents of
//   position, velocity, omega, history, wall_history, radius, mass (in that order).
// Attributes: see the bindings at the end; SI throughout.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "law.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using namespace cfddem;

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
  int axes[3];  // the axes with plane walls (the walls attribute), in order (wall_history's slots)
};

// The slot of i in row j, or -1; the search ends at the row's first empty slot.
template <class T>
inline int64_t slot_of(const Problem<T>& p, int64_t j, int64_t i) {
  const int32_t* row = p.idx + j * p.k;
  const int32_t target = static_cast<int32_t>(i), n = static_cast<int32_t>(p.n);
  for (int64_t s = 0; s < p.k; ++s) {
    if (row[s] == target) return j * p.k + s;
    if (row[s] >= n) break;
  }
  return -1;
}

// One pair i < j (slot: j's place in row i): dem.pair_forces for it.
template <class T>
struct PairRecord {
  V3<T> dr, n, a_i, a_j, v_rel;
  T dist, overlap, l_i, l_j;
  TangentRecord<T> tangent;
  LawRecord<T> law;
};

// False (and nothing else) when the pair does not touch: no force and a zero history, which is
// what the JAX version's masks give, so most slots stop here.
template <class T>
CFDDEM_INLINE bool pair_fwd(const Problem<T>& p, int64_t i, int64_t j, int64_t slot, PairRecord<T>& r) {
  r.dr = load(p.x + 3 * j) - load(p.x + 3 * i);  // from i to j
  T* drc[3] = {&r.dr.x, &r.dr.y, &r.dr.z};
  for (int ax = 0; ax < 3; ++ax)  // minimum image on periodic axes
    if (p.periodic[ax]) *drc[ax] -= p.size[ax] * std::nearbyint(*drc[ax] / p.size[ax]);
  T dist2 = dot(r.dr, r.dr);
  r.dist = dist2 > T(0) ? std::sqrt(dist2) : T(0);
  T r_i = p.radius[i], r_j = p.radius[j];
  r.overlap = r_i + r_j - r.dist;
  if (!(dist2 > T(0)) || !(r.overlap > T(0))) return false;
  r.n = (T(1) / r.dist) * r.dr;
  r.l_i = r_i - T(0.5) * r.overlap;
  r.l_j = r_j - T(0.5) * r.overlap;
  r.a_i = r.l_i * r.n;
  r.a_j = -r.l_j * r.n;
  r.v_rel = (load(p.v + 3 * i) + cross(load(p.w + 3 * i), r.a_i)) - (load(p.v + 3 * j) + cross(load(p.w + 3 * j), r.a_j));
  T v_n = dot(r.v_rel, r.n);
  V3<T> v_t = r.v_rel - v_n * r.n;
  V3<T> xi = tangent_fwd(load(p.hist + 3 * slot), r.n, v_t, p.law.dt, r.tangent);
  T m_i = p.mass[i], m_j = p.mass[j];
  law_fwd(p.law, r.overlap, v_n, v_t, xi, m_i * m_j / (m_i + m_j), r_i * r_j / (r_i + r_j), p.mu, r.law);
  return true;
}

// The nearer wall of bounded axis s for particle i: dem.wall_forces for it.
template <class T>
struct WallRecord {
  V3<T> n;
  T overlap, lever;
  bool high;
  TangentRecord<T> tangent;
  LawRecord<T> law;
};

template <class T>
CFDDEM_INLINE bool wall_fwd(const Problem<T>& p, int64_t i, int64_t s, WallRecord<T>& r) {
  int ax = p.axes[s];
  T x = p.x[3 * i + ax], r_i = p.radius[i];
  r.high = x > T(0.5) * p.size[ax];
  T gap = r.high ? p.size[ax] - x : x;
  r.overlap = r_i - gap;
  if (!(r.overlap > T(0))) return false;
  r.n = {0, 0, 0};
  T* nc[3] = {&r.n.x, &r.n.y, &r.n.z};
  *nc[ax] = r.high ? T(1) : T(-1);
  r.lever = r_i - T(0.5) * r.overlap;
  V3<T> v_rel = load(p.v + 3 * i) + r.lever * cross(load(p.w + 3 * i), r.n);
  T v_n = dot(v_rel, r.n);
  V3<T> v_t = v_rel - v_n * r.n;
  V3<T> xi = tangent_fwd(load(p.whist + 3 * (i * p.a + s)), r.n, v_t, p.law.dt, r.tangent);
  law_fwd(p.law, r.overlap, v_n, v_t, xi, p.mass[i], r_i, p.mu_wall, r.law);
  return true;
}

// Rows [begin, end). Each pair is evaluated once, by the row of its smaller index, which writes
// both histories (j's is -xi: the law is antisymmetric in i and j) and adds the reaction to j.
// Forces and torques accumulate into this thread's f, t (N, 3), which start zeroed.
//
// The histories are updated in place (history and hist_out may be one buffer: XLA aliases them,
// which saves a copy of the (N, K, 3) array per substep). Each slot is read only by the row that
// owns its pair, before that row writes it, and written only by that row: so every slot is
// written except those of a pair whose owner's row does not list it, which keep their value.
// A pair stops touching: both slots are zeroed, if the owner's held a history (the other holds
// its negative, or zero).
//
// This relies on the list being symmetric, which the compiled build guarantees (the distance of
// i to j is the same float as that of j to i), and jax-md's does for every touching pair (a pair
// it has in one row only is at the edge of the skin, far from touching; its slots hold zero,
// as a remap gives to a new pair). An overflowing list is cut, not symmetric, but its results are
// thrown away (step.advance_chunk redoes the chunk).
//
// And on each row holding its partners first: a row's walk, and the search of the partner's row
// for the pair's back slot, end at the first empty slot, so that the cost follows the pairs in
// the list and not the slots allotted. Both builds fill rows from the front (jax-md compacts each
// row's candidates; neighbours.cc appends), and every remap leaves an empty slot at zero.
template <class T>
void rows(const Problem<T>& p, int64_t begin, int64_t end, T* f_acc, T* t_acc) {
  const V3<T> zero = {0, 0, 0};
  for (int64_t i = begin; i < end; ++i) {
    V3<T> f = zero, tq = zero;
    for (int64_t s = 0; s < p.k; ++s) {
      int64_t slot = i * p.k + s;
      int64_t j = p.idx[slot];
      if (j >= p.n) break;  // the row's empty slots: nothing to do, their histories hold zero
      if (j <= i) continue;  // row j's pair
      PairRecord<T> pr;
      if (!pair_fwd(p, i, j, slot, pr)) {
        V3<T> held = load(p.hist + 3 * slot);
        if (held.x != T(0) || held.y != T(0) || held.z != T(0)) {
          store(p.hist_out + 3 * slot, zero);
          int64_t back = slot_of(p, j, i);
          if (back >= 0) store(p.hist_out + 3 * back, zero);
        }
        continue;
      }
      const LawRecord<T>& c = pr.law;
      V3<T> f_ij = c.f_t - c.f_n * pr.n;
      store(p.hist_out + 3 * slot, c.xi_out);
      f += f_ij;
      tq += cross(pr.a_i, c.f_t);
      int64_t back = slot_of(p, j, i);
      if (back >= 0) {
        store(p.hist_out + 3 * back, T(-1) * c.xi_out);
        add_to(f_acc + 3 * j, T(-1) * f_ij);
        add_to(t_acc + 3 * j, pr.l_j * cross(pr.n, c.f_t));
      }
    }
    for (int64_t s = 0; s < p.a; ++s) {
      int64_t slot = i * p.a + s;
      WallRecord<T> wr;
      if (!wall_fwd(p, i, s, wr)) {
        store(p.whist_out + 3 * slot, zero);
        continue;
      }
      store(p.whist_out + 3 * slot, wr.law.xi_out);
      f += wr.law.f_t - wr.law.f_n * wr.n;
      tq += wr.lever * cross(wr.n, wr.law.f_t);
    }
    add_to(f_acc + 3 * i, f);
    add_to(t_acc + 3 * i, tq);
  }
}

// Cotangent arrays of the backward pass (outputs), and those it reads (of the forward's outputs).
template <class T>
struct Adjoint {
  const T *force_b, *torque_b, *hist_out_b, *whist_out_b;
  T *x_b, *v_b, *w_b, *hist_b, *whist_b, *radius_b, *mass_b;
};

// The reverse sweep of rows() over all particles (one thread: it is for the gradient's small systems).
template <class T>
void rows_bwd(const Problem<T>& p, const Adjoint<T>& g) {
  PairRecord<T> pr;
  WallRecord<T> wr;
  for (int64_t i = 0; i < p.n; ++i) {
    for (int64_t s = 0; s < p.k; ++s) {
      int64_t slot = i * p.k + s;
      int64_t j = p.idx[slot];
      if (j >= p.n) break;  // the row's empty slots
      if (j <= i) continue;
      if (!pair_fwd(p, i, j, slot, pr)) continue;
      const LawRecord<T>& c = pr.law;
      int64_t back = slot_of(p, j, i);
      V3<T> fi_b = load(g.force_b + 3 * i), ti_b = load(g.torque_b + 3 * i);
      V3<T> fij_b = fi_b, ft_b = {0, 0, 0}, n_b = {0, 0, 0}, ai_b = {0, 0, 0};
      V3<T> xo_b = load(g.hist_out_b + 3 * slot);
      T lj_b = 0;
      ai_b += cross(c.f_t, ti_b);  // torque_i += a_i x f_t
      ft_b += cross(ti_b, pr.a_i);
      if (back >= 0) {
        fij_b -= load(g.force_b + 3 * j);  // force_j -= f_ij
        V3<T> tj_b = load(g.torque_b + 3 * j);  // torque_j += l_j (n x f_t)
        lj_b += dot(cross(pr.n, c.f_t), tj_b);
        V3<T> u_b = pr.l_j * tj_b;
        n_b += cross(c.f_t, u_b);
        ft_b += cross(u_b, pr.n);
        xo_b -= load(g.hist_out_b + 3 * back);  // history_back = -xi_out
      }
      ft_b += fij_b;  // f_ij = f_t - f_n n
      T fn_b = -dot(fij_b, pr.n);
      n_b += (-c.f_n) * fij_b;
      T d_b, vn_b, meff_b, reff_b;
      V3<T> vt_b, xi_b, h_b = {0, 0, 0};
      law_bwd(p.law, c, fn_b, ft_b, xo_b, d_b, vn_b, vt_b, xi_b, meff_b, reff_b);
      tangent_bwd(pr.tangent, pr.n, p.law.dt, xi_b, h_b, n_b, vt_b);
      add_to(g.hist_b + 3 * slot, h_b);
      V3<T> vrel_b = vt_b;  // v_t = v_rel - v_n n
      vn_b -= dot(vt_b, pr.n);
      n_b += (-c.v_n) * vt_b;
      vrel_b += vn_b * pr.n;  // v_n = v_rel . n
      n_b += vn_b * pr.v_rel;
      V3<T> w_i = load(p.w + 3 * i), w_j = load(p.w + 3 * j);
      add_to(g.v_b + 3 * i, vrel_b);  // v_rel = v_i + w_i x a_i - v_j - w_j x a_j
      add_to(g.v_b + 3 * j, T(-1) * vrel_b);
      add_to(g.w_b + 3 * i, cross(pr.a_i, vrel_b));
      ai_b += cross(vrel_b, w_i);
      add_to(g.w_b + 3 * j, T(-1) * cross(pr.a_j, vrel_b));
      V3<T> aj_b = T(-1) * cross(vrel_b, w_j);
      T li_b = dot(ai_b, pr.n);  // a_i = l_i n, a_j = -l_j n
      n_b += pr.l_i * ai_b;
      lj_b -= dot(aj_b, pr.n);
      n_b += (-pr.l_j) * aj_b;
      T r_i = p.radius[i], r_j = p.radius[j], m_i = p.mass[i], m_j = p.mass[j];
      d_b -= T(0.5) * (li_b + lj_b);  // l = r - overlap / 2
      T rs = r_i + r_j, ms = m_i + m_j;
      g.radius_b[i] += li_b + d_b + reff_b * r_j * r_j / (rs * rs);  // overlap = r_i + r_j - dist
      g.radius_b[j] += lj_b + d_b + reff_b * r_i * r_i / (rs * rs);
      g.mass_b[i] += meff_b * m_j * m_j / (ms * ms);
      g.mass_b[j] += meff_b * m_i * m_i / (ms * ms);
      T dist_b = -d_b - dot(n_b, pr.n) / pr.dist;  // n = dr / dist
      V3<T> dr_b = (T(1) / pr.dist) * n_b + dist_b * pr.n;  // dist = |dr|
      add_to(g.x_b + 3 * j, dr_b);
      add_to(g.x_b + 3 * i, T(-1) * dr_b);
    }
    for (int64_t s = 0; s < p.a; ++s) {
      int64_t slot = i * p.a + s;
      if (!wall_fwd(p, i, s, wr)) continue;
      const LawRecord<T>& c = wr.law;
      V3<T> f_b = load(g.force_b + 3 * i), t_b = load(g.torque_b + 3 * i);
      T lever_b = dot(cross(wr.n, c.f_t), t_b);  // torque += lever (n x f_t); n is constant
      V3<T> ft_b = cross(wr.lever * t_b, wr.n);
      ft_b += f_b;  // force += f_t - f_n n
      T fn_b = -dot(f_b, wr.n);
      T d_b, vn_b, meff_b, reff_b;
      V3<T> vt_b, xi_b, h_b = {0, 0, 0}, n_unused = {0, 0, 0};
      law_bwd(p.law, c, fn_b, ft_b, load(g.whist_out_b + 3 * slot), d_b, vn_b, vt_b, xi_b, meff_b, reff_b);
      tangent_bwd(wr.tangent, wr.n, p.law.dt, xi_b, h_b, n_unused, vt_b);
      add_to(g.whist_b + 3 * slot, h_b);
      V3<T> vrel_b = vt_b;
      vn_b -= dot(vt_b, wr.n);
      vrel_b += vn_b * wr.n;
      V3<T> w_i = load(p.w + 3 * i);
      add_to(g.v_b + 3 * i, vrel_b);  // v_rel = v + lever (w x n)
      lever_b += dot(vrel_b, cross(w_i, wr.n));
      add_to(g.w_b + 3 * i, wr.lever * cross(wr.n, vrel_b));
      d_b -= T(0.5) * lever_b;  // lever = r - overlap / 2
      g.radius_b[i] += lever_b + d_b + reff_b;  // overlap = r - gap; r_eff = r
      g.mass_b[i] += meff_b;  // m_eff = m
      g.x_b[3 * i + p.axes[s]] += wr.high ? d_b : -d_b;  // gap = size - x (high) or x
    }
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
  if (p.hist_out != p.hist) std::copy(p.hist, p.hist + 3 * p.n * p.k, p.hist_out);  // rows() updates in place
  // A helper per 1,024 rows at most (two blocks each): below that, scheduling costs more than it saves.
  int64_t n_helpers = pool ? std::max<int64_t>(0, std::min({n_threads, pool->num_threads(), p.n / 1024}) - 1) : 0;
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

// The inputs and constants shared by both handlers.
template <ffi::DataType D>
ffi::Error setup(Problem<ffi::NativeType<D>>& p, ffi::Buffer<D> x, ffi::Buffer<D> v, ffi::Buffer<D> w,
                 ffi::Buffer<D> radius, ffi::Buffer<D> mass, ffi::Buffer<D> hist, ffi::Buffer<D> whist,
                 ffi::Buffer<ffi::S32> idx, ffi::Buffer<D> constants, int64_t hertz, double dt, double size_x,
                 double size_y, double size_z, int64_t periodic, int64_t walls) {
  using T = ffi::NativeType<D>;
  if (constants.element_count() != 7)
    return ffi::Error::InvalidArgument("contact: expected 7 law constants (k_n, k_t, damp, E*, G*, mu, mu_wall)");
  const T* k = constants.typed_data();
  double k_n = k[0], k_t = k[1], damp = k[2], e_star = k[3], g_star = k[4], friction = k[5], wall_friction = k[6];
  auto dims = hist.dimensions();
  auto wdims = whist.dimensions();
  if (x.dimensions().size() != 2 || dims.size() != 3 || wdims.size() != 3)
    return ffi::Error::InvalidArgument("contact: expected position (N, 3), history (N, K, 3), wall_history (N, A, 3)");
  p.x = x.typed_data();
  p.v = v.typed_data();
  p.w = w.typed_data();
  p.radius = radius.typed_data();
  p.mass = mass.typed_data();
  p.hist = hist.typed_data();
  p.whist = whist.typed_data();
  p.idx = idx.typed_data();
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
    if ((walls >> ax) & 1) {
      if (p.periodic[ax]) return ffi::Error::InvalidArgument("contact: a plane wall on a periodic axis");
      p.axes[a++] = ax;
    }
  }
  if (a != p.a) return ffi::Error::InvalidArgument("contact: wall_history needs one slot per plane-wall axis");
  return ffi::Error::Success();
}

template <ffi::DataType D>
ffi::Error Contact(ffi::Buffer<D> x, ffi::Buffer<D> v, ffi::Buffer<D> w, ffi::Buffer<D> radius,
                   ffi::Buffer<D> mass, ffi::Buffer<D> hist, ffi::Buffer<D> whist, ffi::Buffer<ffi::S32> idx,
                   ffi::Buffer<D> constants, ffi::ResultBuffer<D> force, ffi::ResultBuffer<D> torque,
                   ffi::ResultBuffer<D> hist_out, ffi::ResultBuffer<D> whist_out, int64_t hertz, double dt,
                   double size_x, double size_y, double size_z, int64_t periodic, int64_t walls,
                   int64_t threads, ffi::ThreadPool pool) {
  Problem<ffi::NativeType<D>> p;
  ffi::Error err = setup<D>(p, x, v, w, radius, mass, hist, whist, idx, constants, hertz, dt, size_x, size_y, size_z,
                            periodic, walls);
  if (err.failure()) return err;
  p.force = force->typed_data();
  p.torque = torque->typed_data();
  p.hist_out = hist_out->typed_data();
  p.whist_out = whist_out->typed_data();
  contact_rows(p, threads, &pool);
  return ffi::Error::Success();
}

template <ffi::DataType D>
ffi::Error ContactVjp(ffi::Buffer<D> x, ffi::Buffer<D> v, ffi::Buffer<D> w, ffi::Buffer<D> radius,
                      ffi::Buffer<D> mass, ffi::Buffer<D> hist, ffi::Buffer<D> whist, ffi::Buffer<ffi::S32> idx,
                      ffi::Buffer<D> constants, ffi::Buffer<D> force_b, ffi::Buffer<D> torque_b,
                      ffi::Buffer<D> hist_out_b, ffi::Buffer<D> whist_out_b, ffi::ResultBuffer<D> x_b,
                      ffi::ResultBuffer<D> v_b, ffi::ResultBuffer<D> w_b, ffi::ResultBuffer<D> hist_b,
                      ffi::ResultBuffer<D> whist_b, ffi::ResultBuffer<D> radius_b, ffi::ResultBuffer<D> mass_b,
                      int64_t hertz, double dt, double size_x, double size_y, double size_z, int64_t periodic,
                      int64_t walls) {
  using T = ffi::NativeType<D>;
  Problem<T> p;
  ffi::Error err = setup<D>(p, x, v, w, radius, mass, hist, whist, idx, constants, hertz, dt, size_x, size_y, size_z,
                            periodic, walls);
  if (err.failure()) return err;
  Adjoint<T> g{force_b.typed_data(), torque_b.typed_data(), hist_out_b.typed_data(), whist_out_b.typed_data(),
               x_b->typed_data(), v_b->typed_data(), w_b->typed_data(), hist_b->typed_data(),
               whist_b->typed_data(), radius_b->typed_data(), mass_b->typed_data()};
  for (auto [out, size] : {std::pair{g.x_b, 3 * p.n}, {g.v_b, 3 * p.n}, {g.w_b, 3 * p.n}, {g.hist_b, 3 * p.n * p.k},
                           {g.whist_b, 3 * p.n * p.a}, {g.radius_b, p.n}, {g.mass_b, p.n}})
    std::fill(out, out + size, T(0));
  rows_bwd(p, g);
  return ffi::Error::Success();
}

}  // namespace

// The handlers' signatures, in the order of their parameters, spelled out once for both precisions.
#define CFDDEM_CONTACT_INPUTS(D)  \
  ffi::Ffi::Bind()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<D>>()  \
      .Arg<ffi::Buffer<ffi::S32>>()  \
      .Arg<ffi::Buffer<D>>()

#define CFDDEM_FOUR(D) .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()

#define CFDDEM_LAW_ATTRS  \
      .Attr<int64_t>("hertz")  \
      .Attr<double>("dt")  \
      .Attr<double>("size_x")  \
      .Attr<double>("size_y")  \
      .Attr<double>("size_z")  \
      .Attr<int64_t>("periodic")  \
      .Attr<int64_t>("walls")

#define CFDDEM_CONTACT_BINDING(D) \
  CFDDEM_CONTACT_INPUTS(D) CFDDEM_FOUR(D) CFDDEM_LAW_ATTRS.Attr<int64_t>("threads").Ctx<ffi::ThreadPool>()

#define CFDDEM_CONTACT_VJP_BINDING(D)  \
  CFDDEM_CONTACT_INPUTS(D)  \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()  \
      CFDDEM_FOUR(D).Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()  \
      CFDDEM_LAW_ATTRS

XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemContactF32, Contact<ffi::F32>, CFDDEM_CONTACT_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemContactF64, Contact<ffi::F64>, CFDDEM_CONTACT_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemContactVjpF32, ContactVjp<ffi::F32>, CFDDEM_CONTACT_VJP_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(CfddemContactVjpF64, ContactVjp<ffi::F64>, CFDDEM_CONTACT_VJP_BINDING(ffi::F64));
