// The batch of an FFI call under vmap's "expand_dims": every operand has the output's leading
// (batch) dimensions, each either the output's size or 1 (an operand not batched along it).

#ifndef DRS_VPT_JAX_KERNELS_BATCH_H_
#define DRS_VPT_JAX_KERNELS_BATCH_H_

#include <cstdint>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace drs_vpt {

// The leading dimensions of `dims` before its last `minor` ones (empty if it has fewer).
inline std::vector<int64_t> Leading(xla::ffi::Span<const int64_t> dims, size_t minor) {
  return dims.size() < minor ? std::vector<int64_t>()
                             : std::vector<int64_t>(dims.begin(), dims.end() - minor);
}

inline int64_t Count(const std::vector<int64_t>& dims) {
  int64_t count = 1;
  for (int64_t d : dims) count *= d;
  return count;
}

// For each batch element (row-major over `batch`), the index of the operand's element, whose
// leading dimensions `dims[:-minor]` broadcast to `batch`; false if they do not.
inline bool ElementIndex(xla::ffi::Span<const int64_t> dims, size_t minor,
                         const std::vector<int64_t>& batch, std::vector<int64_t>* index) {
  const std::vector<int64_t> lead = Leading(dims, minor);
  if (dims.size() < minor || lead.size() != batch.size()) return false;
  for (size_t i = 0; i < lead.size(); ++i) {
    if (lead[i] != 1 && lead[i] != batch[i]) return false;
  }
  index->assign(Count(batch), 0);
  for (int64_t b = 0; b < Count(batch); ++b) {
    int64_t rest = b, offset = 0, stride = 1;
    for (size_t i = lead.size(); i-- > 0;) {
      offset += (lead[i] == 1 ? 0 : rest % batch[i]) * stride;
      rest /= batch[i];
      stride *= lead[i];
    }
    (*index)[b] = offset;
  }
  return true;
}

}  // namespace drs_vpt

#endif  // DRS_VPT_JAX_KERNELS_BATCH_H_
