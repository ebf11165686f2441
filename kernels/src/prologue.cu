// Runtime prologue (Algorithm 1, eq. quant), one CTA per token row: the arithmetic and its
// bit-exactness argument are in prologue_math.cuh (shared with the register-A GEMM's fused form).
// Thread i owns the 8-element segments i, i + T, i + 2T, ... of the row.
#include "common.cuh"
#include "api.h"
#include "prologue_math.cuh"

namespace fqk {
namespace {

template <typename T, int SEG>
__global__ void __launch_bounds__(512) prologue_kernel(const T* __restrict__ x, const float* __restrict__ inv_scale,
                                                        int8_t* __restrict__ codes, float* __restrict__ delta, int K,
                                                        int beta, int q, float clip, int use_clip, float norm,
                                                        int vec_ok) {
  __shared__ float red[32];
  pdl_wait();     // x may be written by the previous kernel in the stream
  pdl_trigger();  // let the consumer GEMM start streaming its weights now

  const int row = blockIdx.x;
  const int tid = threadIdx.x;
  const int lane = tid & 31;
  const int NTH = blockDim.x;
  float v[SEG][8];
  const int live = pro_live_segments(K, tid, NTH, SEG);
  pro_load<T, SEG>(x + static_cast<size_t>(row) * K, inv_scale, K, vec_ok, tid, NTH, live, v);
  float amax = pro_rotate_amax<SEG>(v, beta, norm, lane, live);
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) amax = fmaxf(amax, __shfl_xor_sync(0xffffffffu, amax, o));
  if (lane == 0) red[tid >> 5] = amax;
  __syncthreads();
  if (tid < 32) {
    float a = (tid < (NTH >> 5)) ? red[tid] : 0.f;
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) a = fmaxf(a, __shfl_xor_sync(0xffffffffu, a, o));
    if (tid == 0) red[0] = a;
  }
  __syncthreads();
  const float d = pro_delta(red[0], q, clip, use_clip);
  if (tid == 0) delta[row] = d;
  pro_store_codes<SEG>(v, d, q, clip, use_clip, codes + static_cast<size_t>(row) * K, K, vec_ok, tid, NTH, live);
}

template <typename T, int SEG>
cudaError_t launch_prologue_t(const PrologueArgs& a, int threads, cudaStream_t stream, bool pdl) {
  cudaLaunchAttribute attr[1];
  const cudaLaunchConfig_t cfg = launch_config(dim3(a.M, 1, 1), dim3(threads, 1, 1), 0, stream, pdl, attr);
  const int vec_ok = a.vec_ok;
  return cudaLaunchKernelEx(&cfg, prologue_kernel<T, SEG>, reinterpret_cast<const T*>(a.x), a.inv_scale, a.codes,
                            a.delta, a.K, a.beta, a.q, a.clip, a.use_clip, a.norm, vec_ok);
}

// Segments per thread: as few as keep the CTA within 512 threads. (Four contiguous segments a
// thread, one shuffle stage at beta = 64, measured 1.5x slower on an H100 on 2026-12-22: a warp's
// 16-byte loads then span 2 KB instead of 512 B, and at a few tokens each thread's longer serial
// chain costs more than the shuffles it saves.)
template <typename T>
cudaError_t launch_prologue_seg(const PrologueArgs& a, cudaStream_t stream, bool pdl) {
  const int segs = (a.K + 7) / 8;
  int seg = 1;
  while (seg < 8 && (segs + seg - 1) / seg > 512) seg *= 2;
  int threads = (segs + seg - 1) / seg;
  threads = ((threads + 31) / 32) * 32;
  if (threads > 512) return cudaErrorInvalidValue;
  switch (seg) {
    case 1: return launch_prologue_t<T, 1>(a, threads, stream, pdl);
    case 2: return launch_prologue_t<T, 2>(a, threads, stream, pdl);
    case 4: return launch_prologue_t<T, 4>(a, threads, stream, pdl);
    default: return launch_prologue_t<T, 8>(a, threads, stream, pdl);
  }
}

}  // namespace

cudaError_t launch_prologue(const PrologueArgs& a, cudaStream_t stream, bool pdl) {
  if (a.M == 0) return cudaSuccess;
  if (a.beta > 256 || a.K > kPrologueMaxK) return cudaErrorInvalidValue;
  switch (a.x_dtype) {
    case IN_BF16: return launch_prologue_seg<__nv_bfloat16>(a, stream, pdl);
    case IN_F16: return launch_prologue_seg<__half>(a, stream, pdl);
    case IN_F32: return launch_prologue_seg<float>(a, stream, pdl);
    default: return cudaErrorInvalidValue;
  }
}

}  // namespace fqk
