// The IRLS normal equations of one pyramid level in one pass over the points: an XLA FFI
// handler for CPU (drs_vpt_jax/align/fused.py registers it; utils/cpp_extension.py builds it).
//
// Per point the math of residuals.linearize + residuals.normal_equations, in float32 as
// there: transform, project, bilinear taps of features and confidences, the six D-reductions
// |r|^2, g_u.g_u, g_u.g_v, g_v.g_v, g_u.r, g_v.r, the robust weight, then the 21 + 6 sums of
// H = sum w A^T (G^T G) A and g = -sum w A^T G^T r, the cost and the count, accumulated in
// float64. No [N, D] intermediate is written. Points that do not count contribute nothing;
// the rules are residuals.py's (in view, positive finite weight, finite reductions).
// With `normalize`, the six reductions of the unit point feature against the normalised
// sample s^ = s / |s| (residuals.normalized_sample) follow from ten dot products of the raw
// point feature f, sample s and its gradients a = ds/du, b = ds/dv, still in one pass.
//
// Leading dimensions are batch dimensions (vmap's "expand_dims": an input's is the output's
// size or 1, shared; drs_vpt::ElementIndex):
//   T [..., 4, 4], points [..., N, 3], point_features [..., N, D], point_weights [..., N],
//   image_features [..., H, W, D], image_weights [..., H, W], K [..., 3, 3]
//   -> H [..., 6, 6], g [..., 6], cost [...], num_valid [...] (int32).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "batch.h"
#include "tasks.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kPrefetch = 16;  // points ahead whose feature taps are prefetched
constexpr int64_t kTaskPoints = 4096;  // points per task of the thread pool
constexpr float kNormEps = 1e-6f;  // residuals.NORM_EPS

enum Robust : int32_t { kL2 = 0, kCauchy = 1, kBarron = 2, kHuber = 3 };

struct Kernel {
  int32_t kind;
  float scale;
  float alpha;

  // (rho(s), rho'(s)) as align/robust.py computes them.
  void operator()(float s, float* rho, float* drho) const {
    const float c2 = scale * scale;
    if (kind == kL2 || (kind == kBarron && alpha == 2.0f)) {
      *rho = s;
      *drho = 1.0f;
    } else if (kind == kCauchy || (kind == kBarron && alpha == 0.0f)) {
      const float x = s / (2.0f * c2);
      *rho = 2.0f * c2 * std::log1p(x);
      *drho = 1.0f / (1.0f + x);
    } else if (kind == kBarron) {
      const float b = std::fmax(std::fabs(alpha - 2.0f), 1e-7f);
      const float a = std::fabs(alpha) > 1e-7f ? alpha : 1e-7f;
      const float base = s / (c2 * b) + 1.0f;
      *rho = 2.0f * c2 * b / a * (std::pow(base, a / 2.0f) - 1.0f);
      *drho = std::pow(base, a / 2.0f - 1.0f);
    } else {  // Huber on |r| with threshold `scale`
      if (s <= c2) {
        *rho = s;
        *drho = 1.0f;
      } else {
        const float root = std::sqrt(s);
        *rho = 2.0f * scale * root - c2;
        *drho = scale / root;
      }
    }
  }
};

// The inputs of a batch of elements, and the handler's attributes. index[i][b]: the element
// of input i (in argument order) that batch element b reads (drs_vpt::ElementIndex).
struct Problem {
  const float *T, *points, *point_features, *point_weights, *image_features, *image_weights, *K;
  int64_t n, h, w, d;
  float border, min_depth;
  bool normalize;
  Kernel robust;
  std::vector<int64_t> index[7];
};

struct Sums {
  double H[6][6] = {};
  double g[6] = {};
  double cost = 0.0;
  int32_t count = 0;

  void Add(const Sums& o) {
    for (int k = 0; k < 6; ++k) {
      for (int l = k; l < 6; ++l) H[k][l] += o.H[k][l];
      g[k] += o.g[k];
    }
    cost += o.cost;
    count += o.count;
  }
};

// Channel c of the bilinear sample at (ax, ay) between the four taps (00, 10, 01, 11) and its
// derivatives along u and v, as geometry.bilinear_sample.
inline void Bilinear(const float* const tap[4], int64_t c, float ax, float ay, float* s,
                     float* du, float* dv) {
  const float f00 = tap[0][c], f10 = tap[1][c], f01 = tap[2][c], f11 = tap[3][c];
  const float top = f00 + ax * (f10 - f00);
  const float bottom = f01 + ax * (f11 - f01);
  *s = top + ay * (bottom - top);
  *du = (f10 - f00) + ay * ((f11 - f01) - (f10 - f00));
  *dv = bottom - top;
}

// |r|^2, g_u.g_u, g_u.g_v, g_v.g_v, g_u.r, g_v.r of the unit point feature f / |f| against
// the normalised bilinear sample s^ = s inv (inv = 1 / max(|s|, eps)), whose gradients are
// g = (a - s^ (s^.a)) inv, from ten dot products over D. With q = s^.s^ (1 unless |s| < eps),
// sa = s^.a, sb = s^.b, fs = f^.s^: |r|^2 = f^.f^ - 2 fs + q, g_u.g_u = inv^2 (a.a - sa^2 (2 - q)),
// g_u.r = inv (a.f^ - sa fs - sa (1 - q)), and likewise for v.
void Reductions(const float* f, const float* const tap[4], float ax, float ay, int64_t d,
                float* sq, float* guu, float* guv, float* gvv, float* bu, float* bv) {
  float ff = 0, fs = 0, ss = 0, aa = 0, ab = 0, bb = 0, sa = 0, sb = 0, af = 0, bf = 0;
#pragma omp simd reduction(+ : ff, fs, ss, aa, ab, bb, sa, sb, af, bf)
  for (int64_t c = 0; c < d; ++c) {
    float s, a, b;
    Bilinear(tap, c, ax, ay, &s, &a, &b);
    ff += f[c] * f[c];
    fs += f[c] * s;
    ss += s * s;
    aa += a * a;
    ab += a * b;
    bb += b * b;
    sa += s * a;
    sb += s * b;
    af += a * f[c];
    bf += b * f[c];
  }
  const float eps2 = kNormEps * kNormEps;
  const float inv = 1.0f / std::sqrt(std::fmax(ss, eps2));
  const float finv = 1.0f / std::sqrt(std::fmax(ff, eps2));
  const float q = ss * inv * inv;
  const float sa_u = sa * inv, sb_u = sb * inv, fs_u = fs * inv * finv;
  *sq = ff * finv * finv - 2.0f * fs_u + q;
  *guu = inv * inv * (aa - sa_u * sa_u * (2.0f - q));
  *guv = inv * inv * (ab - sa_u * sb_u * (2.0f - q));
  *gvv = inv * inv * (bb - sb_u * sb_u * (2.0f - q));
  *bu = inv * (af * finv - sa_u * fs_u - sa_u * (1.0f - q));
  *bv = inv * (bf * finv - sb_u * fs_u - sb_u * (1.0f - q));
}

// The sums over points [begin, end) of element b.
void Accumulate(const Problem& pr, int64_t b, int64_t begin, int64_t end, Sums* out) {
  const int64_t d = pr.d, w = pr.w, h = pr.h;
  const float* T = pr.T + 16 * pr.index[0][b];
  const float* points = pr.points + 3 * pr.n * pr.index[1][b];
  const float* pf = pr.point_features + pr.n * d * pr.index[2][b];
  const float* pw = pr.point_weights + pr.n * pr.index[3][b];
  const float* features = pr.image_features + h * w * d * pr.index[4][b];
  const float* weights = pr.image_weights + h * w * pr.index[5][b];
  const float* K = pr.K + 9 * pr.index[6][b];
  const float fx = K[0], cx = K[2], fy = K[4], cy = K[5];
  const float border = pr.border, min_depth = pr.min_depth;
  const float u_max = static_cast<float>(w - 1) - border;
  const float v_max = static_cast<float>(h - 1) - border;
  const std::vector<float> zeros(d, 0.0f);
  const auto camera = [&](int64_t j, float p[3]) {  // p = R P + t, as geometry.transform
    const float* P = points + 3 * j;
    for (int i = 0; i < 3; ++i) {
      p[i] = P[0] * T[4 * i] + P[1] * T[4 * i + 1] + P[2] * T[4 * i + 2] + T[4 * i + 3];
    }
  };
  for (int64_t j = begin; j < end; ++j) {
    if (j + kPrefetch < end) {  // the taps of a later point: the map is larger than the caches
      float q[3];
      camera(j + kPrefetch, q);
      const float zq = std::fmax(q[2], min_depth);
      const float uq = std::fmin(std::fmax(q[0] / zq * fx + cx, 0.0f), static_cast<float>(w - 1));
      const float vq = std::fmin(std::fmax(q[1] / zq * fy + cy, 0.0f), static_cast<float>(h - 1));
      const float* row = features + (static_cast<int64_t>(vq) * w + static_cast<int64_t>(uq)) * d;
      const bool below = static_cast<int64_t>(vq) + 1 < h;  // the row of the lower taps
      for (int64_t k = 0; k < 2 * d; k += 16) {
        __builtin_prefetch(row + k);
        if (below) __builtin_prefetch(row + w * d + k);
      }
    }
    float p[3];
    camera(j, p);
    const float zc = std::fmax(p[2], min_depth);
    const float u = p[0] / zc * fx + cx, v = p[1] / zc * fy + cy;
    if (!(p[2] > min_depth && u >= border && u <= u_max && v >= border && v <= v_max)) continue;

    const float x0f = std::floor(u), y0f = std::floor(v);
    const float ax = u - x0f, ay = v - y0f;
    const int64_t x0 = static_cast<int64_t>(x0f), y0 = static_cast<int64_t>(y0f);
    const float* tap[4];
    float conf[4];
    for (int k = 0; k < 4; ++k) {  // 00, 10, 01, 11 as (dx, dy); outside the map: zero
      const int64_t x = x0 + (k & 1), y = y0 + (k >> 1);
      const bool inside = x >= 0 && x < w && y >= 0 && y < h;
      tap[k] = inside ? features + (y * w + x) * d : zeros.data();
      conf[k] = inside ? weights[y * w + x] : 0.0f;
    }
    const float c_top = conf[0] + ax * (conf[1] - conf[0]);
    const float c_bottom = conf[2] + ax * (conf[3] - conf[2]);
    const float weight = pw[j] * (c_top + ay * (c_bottom - c_top));
    if (!(weight > 0.0f) || !std::isfinite(weight)) continue;

    const float* f = pf + d * j;
    float sq = 0, guu = 0, guv = 0, gvv = 0, bu = 0, bv = 0;
    if (pr.normalize) {
      Reductions(f, tap, ax, ay, d, &sq, &guu, &guv, &gvv, &bu, &bv);
    } else {
#pragma omp simd reduction(+ : sq, guu, guv, gvv, bu, bv)
      for (int64_t c = 0; c < d; ++c) {
        float sample, gu, gv;
        Bilinear(tap, c, ax, ay, &sample, &gu, &gv);
        const float r = f[c] - sample;
        sq += r * r;
        guu += gu * gu;
        guv += gu * gv;
        gvv += gv * gv;
        bu += gu * r;
        bv += gv * r;
      }
    }
    // du/dxi: [du/dp', p' x (du/dp' rows)] for the left update (residuals.uv_jacobian).
    const float iz = 1.0f / zc;
    const float a_u[3] = {fx * iz, 0.0f, -fx * p[0] * iz * iz};
    const float a_v[3] = {0.0f, fy * iz, -fy * p[1] * iz * iz};
    float Au[6], Av[6];
    for (int i = 0; i < 3; ++i) {
      Au[i] = a_u[i];
      Av[i] = a_v[i];
    }
    Au[3] = p[1] * a_u[2] - p[2] * a_u[1];
    Au[4] = p[2] * a_u[0] - p[0] * a_u[2];
    Au[5] = p[0] * a_u[1] - p[1] * a_u[0];
    Av[3] = p[1] * a_v[2] - p[2] * a_v[1];
    Av[4] = p[2] * a_v[0] - p[0] * a_v[2];
    Av[5] = p[0] * a_v[1] - p[1] * a_v[0];
    float a_sum = 0.0f;
    for (int i = 0; i < 6; ++i) a_sum += Au[i] + Av[i];
    if (!std::isfinite(sq + guu + gvv + guv + bu + bv) || !std::isfinite(a_sum)) continue;

    float rho, drho;
    pr.robust(sq, &rho, &drho);
    const double wr = static_cast<double>(weight * drho);
    const double muu = wr * guu, muv = wr * guv, mvv = wr * gvv;
    const double eu = wr * bu, ev = wr * bv;
    for (int k = 0; k < 6; ++k) {
      const double hu = muu * Au[k] + muv * Av[k], hv = muv * Au[k] + mvv * Av[k];
      for (int l = k; l < 6; ++l) out->H[k][l] += hu * Au[l] + hv * Av[l];
      out->g[k] -= eu * Au[k] + ev * Av[k];
    }
    out->cost += static_cast<double>(weight * rho);
    out->count += 1;
  }
}

ffi::Error NormalEquationsImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> T,
                               ffi::Buffer<ffi::F32> points, ffi::Buffer<ffi::F32> point_features,
                               ffi::Buffer<ffi::F32> point_weights,
                               ffi::Buffer<ffi::F32> image_features,
                               ffi::Buffer<ffi::F32> image_weights, ffi::Buffer<ffi::F32> K,
                               float border, float min_depth, int32_t normalize,
                               int32_t robust_kind,
                               float robust_scale, float robust_alpha,
                               ffi::ResultBuffer<ffi::F32> H, ffi::ResultBuffer<ffi::F32> g,
                               ffi::ResultBuffer<ffi::F32> cost,
                               ffi::ResultBuffer<ffi::S32> num_valid) {
  const auto pdims = points.dimensions();
  const auto fdims = image_features.dimensions();
  const size_t fr = fdims.size();
  const std::vector<int64_t> batch = drs_vpt::Leading(H->dimensions(), 2);
  if (pdims.size() < 2 || pdims[pdims.size() - 1] != 3 || fr < 3 ||
      point_features.dimensions()[point_features.dimensions().size() - 1] != fdims[fr - 1]) {
    return ffi::Error::InvalidArgument(
        "normal_equations: expected points [..., N, 3], point_features [..., N, D] and "
        "image_features [..., H, W, D]");
  }
  const int64_t n = pdims[pdims.size() - 2];
  Problem problem{T.typed_data(), points.typed_data(), point_features.typed_data(),
                  point_weights.typed_data(), image_features.typed_data(),
                  image_weights.typed_data(), K.typed_data(), n, fdims[fr - 3], fdims[fr - 2],
                  fdims[fr - 1], border, min_depth, normalize != 0,
                  Kernel{robust_kind, robust_scale, robust_alpha}};
  const ffi::Span<const int64_t> dims[7] = {
      T.dimensions(), pdims, point_features.dimensions(), point_weights.dimensions(), fdims,
      image_weights.dimensions(), K.dimensions()};
  const size_t minor[7] = {2, 2, 2, 1, 3, 2, 2};
  for (int i = 0; i < 7; ++i) {
    if (!drs_vpt::ElementIndex(dims[i], minor[i], batch, &problem.index[i])) {
      return ffi::Error::InvalidArgument(
          "normal_equations: an input's batch dimensions do not broadcast to the output's");
    }
  }
  const int64_t num = drs_vpt::Count(batch);
  // Tasks of kTaskPoints points of one element, added in task order (drs_vpt::RunTasks).
  const int64_t per_element = std::max<int64_t>(1, (n + kTaskPoints - 1) / kTaskPoints);
  std::vector<Sums> partial(num * per_element);
  drs_vpt::RunTasks(pool, num * per_element, [&](int64_t t) {
    const int64_t begin = (t % per_element) * kTaskPoints;
    Accumulate(problem, t / per_element, begin, std::min(begin + kTaskPoints, n), &partial[t]);
  });
  for (int64_t b = 0; b < num; ++b) {
    Sums sums;
    for (int64_t t = 0; t < per_element; ++t) sums.Add(partial[b * per_element + t]);
    float* Hb = H->typed_data() + 36 * b;
    for (int k = 0; k < 6; ++k) {
      for (int l = 0; l < 6; ++l) {
        Hb[6 * k + l] = static_cast<float>(k <= l ? sums.H[k][l] : sums.H[l][k]);
      }
      g->typed_data()[6 * b + k] = static_cast<float>(sums.g[k]);
    }
    cost->typed_data()[b] = static_cast<float>(sums.cost);
    num_valid->typed_data()[b] = sums.count;
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DrsVptNormalEquations, NormalEquationsImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // T
                                  .Arg<ffi::Buffer<ffi::F32>>()  // points
                                  .Arg<ffi::Buffer<ffi::F32>>()  // point_features
                                  .Arg<ffi::Buffer<ffi::F32>>()  // point_weights
                                  .Arg<ffi::Buffer<ffi::F32>>()  // image_features
                                  .Arg<ffi::Buffer<ffi::F32>>()  // image_weights
                                  .Arg<ffi::Buffer<ffi::F32>>()  // K
                                  .Attr<float>("border")
                                  .Attr<float>("min_depth")
                                  .Attr<int32_t>("normalize")
                                  .Attr<int32_t>("robust_kind")
                                  .Attr<float>("robust_scale")
                                  .Attr<float>("robust_alpha")
                                  .Ret<ffi::Buffer<ffi::F32>>()  // H
                                  .Ret<ffi::Buffer<ffi::F32>>()  // g
                                  .Ret<ffi::Buffer<ffi::F32>>()  // cost
                                  .Ret<ffi::Buffer<ffi::S32>>());  // num_valid
