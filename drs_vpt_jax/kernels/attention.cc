// Multi-head dot-product attention on CPU, fused: an XLA FFI handler
// (models/fused_attention.py registers it).
//
//   out[t, h] = sum over valid keys s of softmax_s(q[t, h] . k[s, h] / sqrt(d)) v[s, h],
//
// zero where no key is valid. Per task (a head of one batch element and a chunk of its query
// rows) the valid keys are packed once, K^T and V in 16-wide column tiles; then per block of
// kBlock queries the logits [kBlock, S] are one register-tiled GEMM, the softmax is taken in
// place (a vectorised exp), and P V is a second GEMM divided by the row sums. The block's
// logits stay in the core's L2 cache: nothing of size [heads, T, S] reaches memory, where
// XLA:CPU's attention writes and reads the whole logits. Each output row is computed the same
// way whatever the chunking, so the result does not depend on the number of threads.
//
// Shapes: q [..., T, H, d], k and v [..., S, H, d] float32, key_valid [..., S] bool ->
// out [..., T, H, d]. Leading dimensions are batch dimensions (vmap's "expand_dims": an
// operand's is the output's size or 1; drs_vpt::ElementIndex).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "batch.h"
#include "tasks.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kBlock = 48;  // query rows per block (a multiple of kTile)
constexpr int64_t kTile = 6;    // rows per register tile
constexpr int64_t kWidth = 16;  // columns per register tile (two 8-float vectors)

typedef float v8 __attribute__((vector_size(32)));
typedef int32_t i8 __attribute__((vector_size(32)));

inline v8 Load(const float* p) {
  v8 x;
  std::memcpy(&x, p, sizeof(v8));
  return x;
}

inline void Store(float* p, v8 x) { std::memcpy(p, &x, sizeof(v8)); }

inline v8 Splat(float s) { return v8{s, s, s, s, s, s, s, s}; }

// exp(x) for x <= 0 to about 1 ulp (Cephes' expf polynomial on [-ln 2 / 2, ln 2 / 2]); below
// -87.3 it returns 2^-126 instead of a denormal or zero, which a softmax row cannot tell apart.
inline v8 Exp(v8 x) {
  x = x < Splat(-87.33654f) ? Splat(-87.33654f) : x;
  const v8 magic = Splat(12582912.0f);  // 1.5 * 2^23: adding it rounds to an integer
  const v8 n = (x * Splat(1.44269504f) + magic) - magic;
  const v8 r = (x - n * Splat(0.693359375f)) + n * Splat(2.12194440e-4f);
  v8 p = Splat(1.9875691500e-4f);
  p = p * r + Splat(1.3981999507e-3f);
  p = p * r + Splat(8.3334519073e-3f);
  p = p * r + Splat(4.1665795894e-2f);
  p = p * r + Splat(1.6666665459e-1f);
  p = p * r + Splat(5.0000001201e-1f);
  const v8 y = p * r * r + r + Splat(1.0f);
  const i8 bits = (__builtin_convertvector(n, i8) + 127) << 23;
  v8 scale;
  std::memcpy(&scale, &bits, sizeof(v8));
  return y * scale;
}

inline float Sum(v8 x) {
  float s = 0.0f;
  for (int i = 0; i < 8; ++i) s += x[i];
  return s;
}

// The valid keys of one head, packed: K^T and V as column tiles [tiles][rows][16], zero-padded.
struct Keys {
  int64_t m = 0, m_pad = 0;  // valid keys; rounded up to kWidth
  std::vector<float> kt;     // [m_pad / 16][d][16]: key tile j, dimension i, key 16 j + c
  std::vector<float> v;      // [d_pad / 16][m][16]: value tile j, key s, dimension 16 j + c
};

void PackKeys(const float* k, const float* v, const bool* valid, int64_t s_len, int64_t stride,
              int64_t d, Keys* keys) {
  std::vector<int64_t> rows;
  for (int64_t s = 0; s < s_len; ++s) {
    if (valid[s]) rows.push_back(s);
  }
  const int64_t m = rows.size(), m_pad = (m + kWidth - 1) / kWidth * kWidth;
  const int64_t d_pad = (d + kWidth - 1) / kWidth * kWidth;
  keys->m = m;
  keys->m_pad = m_pad;
  keys->kt.assign(m_pad * d, 0.0f);
  keys->v.assign(d_pad * m, 0.0f);
  for (int64_t s = 0; s < m; ++s) {
    const float* ks = k + rows[s] * stride;
    const float* vs = v + rows[s] * stride;
    float* kt = keys->kt.data() + (s / kWidth) * d * kWidth + s % kWidth;
    for (int64_t i = 0; i < d; ++i) {
      kt[i * kWidth] = ks[i];
      keys->v[(i / kWidth) * m * kWidth + s * kWidth + i % kWidth] = vs[i];
    }
  }
}

// logits[r, :m_pad] = q[r] K^T for r < rows (q [rows + kTile, d] contiguous, zero-padded;
// the columns of padding keys are -inf), and top[r] = max_s logits[r, s].
void Logits(const Keys& keys, const float* q, int64_t rows, int64_t d, float* logits,
            float* top) {
  v8 row_max[kBlock + kTile];
  std::fill_n(row_max, rows + kTile, Splat(-INFINITY));
  for (int64_t j = 0; j < keys.m_pad; j += kWidth) {
    const float* kt = keys.kt.data() + j * d;
    const v8 lane = {0, 1, 2, 3, 4, 5, 6, 7};  // the last tile's padding keys
    const i8 real[2] = {lane < Splat(keys.m - j), lane + Splat(8) < Splat(keys.m - j)};
    for (int64_t t = 0; t < rows; t += kTile) {
      v8 acc[kTile][2] = {};
      const float* a = q + t * d;
      for (int64_t i = 0; i < d; ++i) {
        const v8 k0 = Load(kt + i * kWidth), k1 = Load(kt + i * kWidth + 8);
        for (int64_t r = 0; r < kTile; ++r) {
          const v8 s = Splat(a[r * d + i]);
          acc[r][0] += s * k0;
          acc[r][1] += s * k1;
        }
      }
      for (int64_t r = 0; r < kTile; ++r) {  // logits has kTile spare rows
        if (j + kWidth > keys.m) {
          for (int h = 0; h < 2; ++h) acc[r][h] = real[h] ? acc[r][h] : Splat(-INFINITY);
        }
        Store(logits + (t + r) * keys.m_pad + j, acc[r][0]);
        Store(logits + (t + r) * keys.m_pad + j + 8, acc[r][1]);
        const v8 m = acc[r][0] > acc[r][1] ? acc[r][0] : acc[r][1];
        row_max[t + r] = m > row_max[t + r] ? m : row_max[t + r];
      }
    }
  }
  for (int64_t r = 0; r < rows; ++r) {
    top[r] = row_max[r][0];
    for (int c = 1; c < 8; ++c) top[r] = std::max(top[r], row_max[r][c]);
  }
}

// Row [m] of logits to exp(l - top) in place (top: the row's max); returns the row's sum.
float SoftmaxNumerator(float* row, int64_t m, float top) {
  const int64_t wide = m - m % 8;
  v8 sum = {};
  for (int64_t s = 0; s < wide; s += 8) {
    const v8 e = Exp(Load(row + s) - Splat(top));
    Store(row + s, e);
    sum += e;
  }
  float total = Sum(sum);
  for (int64_t s = wide; s < m; ++s) {
    row[s] = std::exp(row[s] - top);
    total += row[s];
  }
  return total;
}

// out[r] = p[r, :m] V / sums[r] for r < rows; out rows `stride` apart.
void Values(const Keys& keys, const float* p, const float* sums, int64_t rows, int64_t d,
            float* out, int64_t stride) {
  const int64_t m = keys.m;
  for (int64_t j = 0; j < d; j += kWidth) {
    const float* v = keys.v.data() + j * m;
    const int64_t width = std::min(kWidth, d - j);
    for (int64_t t = 0; t < rows; t += kTile) {
      v8 acc[kTile][2] = {};
      for (int64_t s = 0; s < m; ++s) {
        const v8 v0 = Load(v + s * kWidth), v1 = Load(v + s * kWidth + 8);
        for (int64_t r = 0; r < kTile; ++r) {
          const v8 w = Splat(p[(t + r) * keys.m_pad + s]);
          acc[r][0] += w * v0;
          acc[r][1] += w * v1;
        }
      }
      for (int64_t r = 0; r < std::min(kTile, rows - t); ++r) {
        float* o = out + (t + r) * stride + j;
        const float inv = 1.0f / sums[t + r];
        for (int64_t c = 0; c < width; ++c) o[c] = (c < 8 ? acc[r][0][c] : acc[r][1][c - 8]) * inv;
      }
    }
  }
}

struct Head {
  const float *q, *k, *v;  // row 0 of this head: rows H d apart
  const bool* valid;       // [S]
  float* out;
  int64_t s_len, heads, d;
};

// Query rows [begin, end) of one head.
void AttendRows(const Head& hd, int64_t begin, int64_t end) {
  const int64_t stride = hd.heads * hd.d, d = hd.d;
  Keys keys;
  PackKeys(hd.k, hd.v, hd.valid, hd.s_len, stride, d, &keys);
  if (keys.m == 0) {
    for (int64_t t = begin; t < end; ++t) std::fill_n(hd.out + t * stride, d, 0.0f);
    return;
  }
  const float scale = 1.0f / std::sqrt(static_cast<float>(d));
  std::vector<float> q((kBlock + kTile) * d, 0.0f);
  std::vector<float> logits((kBlock + kTile) * keys.m_pad, 0.0f);
  float top[kBlock], sums[kBlock];
  for (int64_t t0 = begin; t0 < end; t0 += kBlock) {
    const int64_t rows = std::min(kBlock, end - t0);
    for (int64_t r = 0; r < rows; ++r) {
      for (int64_t i = 0; i < d; ++i) q[r * d + i] = hd.q[(t0 + r) * stride + i] * scale;
    }
    std::fill(q.begin() + rows * d, q.end(), 0.0f);
    Logits(keys, q.data(), rows, d, logits.data(), top);
    for (int64_t r = 0; r < rows; ++r) {
      sums[r] = SoftmaxNumerator(logits.data() + r * keys.m_pad, keys.m, top[r]);
    }
    Values(keys, logits.data(), sums, rows, d, hd.out + t0 * stride, stride);
  }
}

ffi::Error AttentionImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                         ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::PRED> key_valid,
                         ffi::ResultBuffer<ffi::F32> out) {
  const auto qd = q.dimensions(), kd = k.dimensions(), vd = v.dimensions(),
             md = key_valid.dimensions();
  const size_t r = qd.size();
  if (r < 3 || kd.size() != r || vd.size() != r || md.size() != r - 2 ||
      !std::equal(kd.begin(), kd.end(), vd.begin()) || kd[r - 1] != qd[r - 1] ||
      kd[r - 2] != qd[r - 2] || md[r - 3] != kd[r - 3]) {
    return ffi::Error::InvalidArgument("attention: expected q [..., T, H, d], k and v "
                                       "[..., S, H, d], key_valid [..., S]");
  }
  const int64_t t_len = qd[r - 3], s_len = kd[r - 3], heads = qd[r - 2], d = qd[r - 1];
  const std::vector<int64_t> batch = drs_vpt::Leading(out->dimensions(), 3);
  std::vector<int64_t> index[4];  // q, k, v, key_valid: the element each b reads
  const ffi::Span<const int64_t> dims[4] = {qd, kd, vd, md};
  const size_t minor[4] = {3, 3, 3, 1};
  for (int i = 0; i < 4; ++i) {
    if (!drs_vpt::ElementIndex(dims[i], minor[i], batch, &index[i])) {
      return ffi::Error::InvalidArgument(
          "attention: an input's batch dimensions do not broadcast to the output's");
    }
  }
  // A task per head and chunk of query blocks; chunks small enough for 4 tasks per thread.
  const int64_t heads_total = drs_vpt::Count(batch) * heads;
  if (t_len == 0 || heads_total == 0) return ffi::Error::Success();
  const int64_t blocks = std::max<int64_t>(1, (t_len + kBlock - 1) / kBlock);
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t chunks = std::min(blocks, (4 * threads + heads_total - 1) / heads_total);
  const int64_t chunk = (blocks + chunks - 1) / chunks * kBlock;
  const int64_t per_head = (t_len + chunk - 1) / chunk;
  drs_vpt::RunTasks(pool, heads_total * per_head, [&](int64_t task) {
    const int64_t bh = task / per_head, b = bh / heads, h = bh % heads;
    const int64_t begin = (task % per_head) * chunk;
    const int64_t q_rows = t_len * heads * d, kv_rows = s_len * heads * d;
    const Head hd{q.typed_data() + index[0][b] * q_rows + h * d,
                  k.typed_data() + index[1][b] * kv_rows + h * d,
                  v.typed_data() + index[2][b] * kv_rows + h * d,
                  key_valid.typed_data() + index[3][b] * s_len,
                  out->typed_data() + b * q_rows + h * d, s_len, heads, d};
    AttendRows(hd, begin, std::min(begin + chunk, t_len));
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DrsVptAttention, AttentionImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // q
                                  .Arg<ffi::Buffer<ffi::F32>>()   // k
                                  .Arg<ffi::Buffer<ffi::F32>>()   // v
                                  .Arg<ffi::Buffer<ffi::PRED>>()  // key_valid
                                  .Ret<ffi::Buffer<ffi::F32>>());  // out
