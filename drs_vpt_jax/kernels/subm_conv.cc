// Submanifold 3x3x3 convolution over a neighbour table, touching only the neighbours that
// exist: an XLA FFI handler for CPU (models/sparse_conv.py registers it).
//
//   out[i] = bias + sum over offsets k with 0 <= nbr[i, k] < N of  x[nbr[i, k]] W_k,
//   W_k = kernel[k C : (k + 1) C]  (the layout of models/ptv3.SubmConv's [27 C, C_out] kernel).
//
// The dense form multiplies all 27 slots of every row ([N, 27 C] x [27 C, C_out]); a LiDAR
// voxel has a few real neighbours, so this does a fraction of its multiply-adds. Per task (a
// block of output rows) and offset: the rows that have that neighbour, their inputs gathered
// into a contiguous block, times W_k in a 6 x 16 register tile, added to the outputs. Tasks
// own their output rows, so the result does not depend on the number of threads.
//
// Shapes: x [..., N, C], neighbours [..., N, 27] int32 (outside [0, N): none), kernel
// [..., 27 C, C_out], bias [..., C_out] -> out [..., N, C_out]. Leading dimensions are batch
// dimensions (vmap's "expand_dims": an input's is the output's size or 1, shared weights;
// drs_vpt::ElementIndex).

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "batch.h"
#include "tasks.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kOffsets = 27;
constexpr int64_t kTaskRows = 256;  // output rows per task, at least (but see kMinTaskRows)
constexpr int64_t kMinTaskRows = 32;  // when there are fewer rows than threads x kTaskRows
constexpr int64_t kTile = 6;        // gathered rows per register tile
constexpr int64_t kWidth = 16;      // output channels per register tile (two 8-float vectors)

typedef float v8 __attribute__((vector_size(32)));

struct Conv {
  const float* x;            // [N, C]
  const int32_t* neighbours;  // [N, 27]
  const float* kernel;       // [27 C, C_out]
  const float* bias;         // [C_out]
  float* out;                // [N, C_out]
  int64_t n, c, c_out;
};

// out[rows[r]] += block[r] W for r < m, W [C, C_out] (row-major), block [m, C] contiguous.
void AddProducts(const Conv& cv, const float* W, const float* block, const int64_t* rows,
                 int64_t m) {
  const int64_t c = cv.c, c_out = cv.c_out;
  const int64_t wide = c_out - c_out % kWidth;
  for (int64_t j = 0; j < wide; j += kWidth) {
    for (int64_t t = 0; t < m; t += kTile) {
      const int64_t rows_here = std::min(kTile, m - t);
      v8 acc[kTile][2] = {};
      const float* a = block + t * c;
      for (int64_t k = 0; k < c; ++k) {
        v8 w0, w1;
        std::memcpy(&w0, W + k * c_out + j, sizeof(v8));
        std::memcpy(&w1, W + k * c_out + j + 8, sizeof(v8));
        for (int64_t r = 0; r < kTile; ++r) {  // rows past rows_here read the zero padding
          const float s = a[r * c + k];
          acc[r][0] += s * w0;
          acc[r][1] += s * w1;
        }
      }
      for (int64_t r = 0; r < rows_here; ++r) {
        float* o = cv.out + rows[t + r] * c_out + j;
        for (int64_t q = 0; q < 8; ++q) {
          o[q] += acc[r][0][q];
          o[q + 8] += acc[r][1][q];
        }
      }
    }
  }
  for (int64_t r = 0; r < m; ++r) {  // the last C_out % 16 channels
    float* o = cv.out + rows[r] * c_out;
    for (int64_t k = 0; k < c; ++k) {
      const float s = block[r * c + k];
      for (int64_t q = wide; q < c_out; ++q) o[q] += s * W[k * c_out + q];
    }
  }
}

// Output rows [begin, end).
void ConvRows(const Conv& cv, int64_t begin, int64_t end) {
  const int64_t c = cv.c, c_out = cv.c_out;
  for (int64_t i = begin; i < end; ++i) std::memcpy(cv.out + i * c_out, cv.bias, c_out * 4);
  // Gathered inputs, padded by a tile of zero rows that the register tile may read.
  std::vector<float> block((end - begin + kTile) * c, 0.0f);
  std::vector<int64_t> rows(end - begin);
  for (int64_t k = 0; k < kOffsets; ++k) {
    int64_t m = 0;
    for (int64_t i = begin; i < end; ++i) {
      const int32_t j = cv.neighbours[i * kOffsets + k];
      if (j < 0 || j >= cv.n) continue;
      std::memcpy(block.data() + m * c, cv.x + j * c, c * 4);
      rows[m++] = i;
    }
    std::fill(block.begin() + m * c, block.begin() + (m + kTile) * c, 0.0f);
    AddProducts(cv, cv.kernel + k * c * c_out, block.data(), rows.data(), m);
  }
}

ffi::Error SubmConvImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x,
                        ffi::Buffer<ffi::S32> neighbours, ffi::Buffer<ffi::F32> kernel,
                        ffi::Buffer<ffi::F32> bias, ffi::ResultBuffer<ffi::F32> out) {
  const auto xd = x.dimensions(), nd = neighbours.dimensions(), kd = kernel.dimensions();
  if (xd.size() < 2 || nd.size() < 2 || kd.size() < 2 || nd[nd.size() - 1] != kOffsets ||
      nd[nd.size() - 2] != xd[xd.size() - 2] || kd[kd.size() - 2] != kOffsets * xd[xd.size() - 1]) {
    return ffi::Error::InvalidArgument("subm_conv: expected x [..., N, C], neighbours "
                                       "[..., N, 27], kernel [..., 27 C, C_out]");
  }
  const int64_t n = xd[xd.size() - 2], c = xd[xd.size() - 1], c_out = kd[kd.size() - 1];
  const std::vector<int64_t> batch = drs_vpt::Leading(out->dimensions(), 2);
  std::vector<int64_t> index[4];  // x, neighbours, kernel, bias: the element each b reads
  const ffi::Span<const int64_t> dims[4] = {xd, nd, kd, bias.dimensions()};
  const size_t minor[4] = {2, 2, 2, 1};
  for (int i = 0; i < 4; ++i) {
    if (!drs_vpt::ElementIndex(dims[i], minor[i], batch, &index[i])) {
      return ffi::Error::InvalidArgument(
          "subm_conv: an input's batch dimensions do not broadcast to the output's");
    }
  }
  // Each task streams all 27 W_k [C, C_out] once and gathers about 1/3 of its rows per
  // offset: rows ~ 4 C_out balance the two (small C: the gathered block stays in cache; large
  // C: the weights are read fewer times); but at least one task per thread where rows allow.
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t task_rows = std::max<int64_t>(
      kMinTaskRows, std::min(std::max(kTaskRows, 4 * c_out), (n + threads - 1) / threads));
  const int64_t per_element = std::max<int64_t>(1, (n + task_rows - 1) / task_rows);
  drs_vpt::RunTasks(pool, drs_vpt::Count(batch) * per_element, [&](int64_t t) {
    const int64_t b = t / per_element, begin = (t % per_element) * task_rows;
    const Conv cv{x.typed_data() + index[0][b] * n * c,
                  neighbours.typed_data() + index[1][b] * n * kOffsets,
                  kernel.typed_data() + index[2][b] * kOffsets * c * c_out,
                  bias.typed_data() + index[3][b] * c_out, out->typed_data() + b * n * c_out,
                  n, c, c_out};
    ConvRows(cv, begin, std::min(begin + task_rows, n));
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DrsVptSubmConv, SubmConvImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x
                                  .Arg<ffi::Buffer<ffi::S32>>()  // neighbours
                                  .Arg<ffi::Buffer<ffi::F32>>()  // kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()  // bias
                                  .Ret<ffi::Buffer<ffi::F32>>());  // out
