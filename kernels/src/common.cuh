// Shared device helpers for the FoldQuantVLA kernels: PTX wrappers (cp.async, mma.sync,
// programmatic dependent launch, wgmma fences), INT4 unpacking and the integer epilogue.
// Numerical contract: docs/numerics.md. Design notes: docs/kernels.md.
#pragma once

#include <cstdint>
#include <cuda_runtime.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#define FQ_DEV __device__ __forceinline__

namespace fqk {

// Output dtypes understood by every GEMM epilogue (kept in sync with api.h).
enum OutDType : int { OUT_BF16 = 0, OUT_F16 = 1, OUT_F32 = 2 };

FQ_DEV uint32_t smem_u32(const void* p) { return static_cast<uint32_t>(__cvta_generic_to_shared(p)); }

// 16-byte global->shared async copy; zero-fills the destination when !valid (no bytes read).
FQ_DEV void cp_async16(uint32_t dst, const void* src, bool valid) {
  const int n = valid ? 16 : 0;
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(dst), "l"(src), "r"(n) : "memory");
}
FQ_DEV void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
template <int N>
FQ_DEV void cp_async_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N) : "memory");
}

// Programmatic dependent launch (sm_90+). wait: block until the preceding grid in the stream
// has completed and its writes are visible (no-op when launched without the PDL attribute).
// trigger: allow the next grid to be scheduled. Both are no-ops below sm_90.
FQ_DEV void pdl_wait() {
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900)
  asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
}
FQ_DEV void pdl_trigger() {
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900)
  asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
#endif
}

FQ_DEV uint4 lds128(uint32_t addr) {
  uint4 v;
  asm volatile("ld.shared.v4.u32 {%0,%1,%2,%3}, [%4];\n" : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w) : "r"(addr));
  return v;
}
FQ_DEV void sts32(uint32_t addr, float v) {
  asm volatile("st.shared.f32 [%0], %1;\n" ::"r"(addr), "f"(v) : "memory");
}
FQ_DEV void sts64(uint32_t addr, float a, float b) {
  asm volatile("st.shared.v2.f32 [%0], {%1, %2};\n" ::"r"(addr), "f"(a), "f"(b) : "memory");
}
FQ_DEV void sts128(uint32_t addr, uint32_t a, uint32_t b, uint32_t c, uint32_t d) {
  asm volatile("st.shared.v4.u32 [%0], {%1,%2,%3,%4};\n" ::"r"(addr), "r"(a), "r"(b), "r"(c), "r"(d) : "memory");
}

// D += A(16x32 s8, row) * B(32x8 s8, col), int32 accumulate (native IMMA on sm_80..sm_90).
FQ_DEV void mma_s8(int (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2, uint32_t a3, uint32_t b0, uint32_t b1) {
  asm("mma.sync.aligned.m16n8k32.row.col.s32.s8.s8.s32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
      : "+r"(c[0]), "+r"(c[1]), "+r"(c[2]), "+r"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}
// D += A(16x64 s4) * B(64x8 s4): native on sm_80..sm_89; a software path on sm_90 (only used
// there by tests that exercise the sm_8x code path).
FQ_DEV void mma_s4(int (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2, uint32_t a3, uint32_t b0, uint32_t b1) {
  asm("mma.sync.aligned.m16n8k64.row.col.s32.s4.s4.s32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
      : "+r"(c[0]), "+r"(c[1]), "+r"(c[2]), "+r"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}
template <typename T>
FQ_DEV void mma_16816(float (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2, uint32_t a3, uint32_t b0, uint32_t b1);
template <>
FQ_DEV void mma_16816<__nv_bfloat16>(float (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2, uint32_t a3, uint32_t b0,
                                     uint32_t b1) {
  asm("mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}
template <>
FQ_DEV void mma_16816<__half>(float (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2, uint32_t a3, uint32_t b0,
                              uint32_t b1) {
  asm("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}

// ---- INT4 unpacking --------------------------------------------------------------------------
// w holds 8 packed codes of the documented layout: byte i = c[2i] (low nibble) | c[2i+1] << 4.
// Returns lo = int8x4 {16 c0, 16 c1, 16 c2, 16 c3} and hi = {16 c4, .., 16 c7}: each code sits in
// the high nibble of its byte, so the byte read as int8 is exactly 16 * code (two's complement).
// The GEMMs accumulate 16x the product and shift right by 4 at the end (exact).
FQ_DEV void unpack8_x16(uint32_t w, uint32_t& lo, uint32_t& hi) {
  const uint32_t e = (w << 4) & 0xF0F0F0F0u;  // {16c0, 16c2, 16c4, 16c6}
  const uint32_t o = w & 0xF0F0F0F0u;         // {16c1, 16c3, 16c5, 16c7}
  lo = __byte_perm(e, o, 0x5140);
  hi = __byte_perm(e, o, 0x7362);
}

// Pack 8 int8 codes (x: c0..c3, y: c4..c7, each in [-8, 7]) into one s4x8 register with code i
// in nibble i (the documented packing order).
FQ_DEV uint32_t pack8_s4(uint32_t x, uint32_t y) {
  uint32_t a = x & 0x0F0F0F0Fu;
  a = a | (a >> 4);  // byte0 = c0 | c1<<4, byte2 = c2 | c3<<4
  uint32_t b = y & 0x0F0F0F0Fu;
  b = b | (b >> 4);
  return __byte_perm(a, b, 0x6420);
}

// Two INT4 codes -> a packed pair of 16-bit floats {code(nibble e), code(nibble e+4)} of w.
// (x & 0x000F000F) ^ MAGIC gives the float 128 + (code + 8) (bf16) or 1024 + (code + 8) (fp16);
// subtracting 136 / 1032 is exact.
template <typename T>
FQ_DEV uint32_t int4pair_to_f16x2(uint32_t w_shifted);
// (a & MASK) ^ c as one LOP3 (immLut 0x6A = (0xF0 & 0xCC) ^ 0xAA). Written as two C++ operations,
// ptxas keeps both constants as immediates and needs two LOP3s (one immediate each): a third of
// the W4A16 unpack. Here c is a register (the magic constant, loaded once).
template <uint32_t MASK>
FQ_DEV uint32_t and_xor(uint32_t a, uint32_t c) {
  uint32_t d;
  asm("lop3.b32 %0, %1, %2, %3, 0x6A;\n" : "=r"(d) : "r"(a), "n"(MASK), "r"(c));
  return d;
}
template <>
FQ_DEV uint32_t int4pair_to_f16x2<__nv_bfloat16>(uint32_t ws) {
  uint32_t v = and_xor<0x000F000Fu>(ws, 0x43084308u);
  __nv_bfloat162 r = __hsub2(*reinterpret_cast<__nv_bfloat162*>(&v), __floats2bfloat162_rn(136.f, 136.f));
  return *reinterpret_cast<uint32_t*>(&r);
}
template <>
FQ_DEV uint32_t int4pair_to_f16x2<__half>(uint32_t ws) {
  uint32_t v = and_xor<0x000F000Fu>(ws, 0x64086408u);
  __half2 r = __hsub2(*reinterpret_cast<__half2*>(&v), __floats2half2_rn(1032.f, 1032.f));
  return *reinterpret_cast<uint32_t*>(&r);
}

// ---- Epilogue (eq. integer) --------------------------------------------------------------------
// y = (float(acc) * delta_t) * s_j + b_j with the reference's operation order (no contraction),
// so float32 outputs are bit-identical to fq.integer.integer_linear; then one rounding to out.
FQ_DEV float epi_int(int acc, float d, float s, float b, bool has_bias) {
  float y = __fmul_rn(__fmul_rn(__int2float_rn(acc), d), s);
  return has_bias ? __fadd_rn(y, b) : y;
}

FQ_DEV void store1(void* out, int dt, size_t idx, float v) {
  if (dt == OUT_BF16) reinterpret_cast<__nv_bfloat16*>(out)[idx] = __float2bfloat16_rn(v);
  else if (dt == OUT_F16) reinterpret_cast<__half*>(out)[idx] = __float2half_rn(v);
  else reinterpret_cast<float*>(out)[idx] = v;
}
// Two consecutive outputs (idx even and the row 8-byte aligned in every dtype).
FQ_DEV void store2(void* out, int dt, size_t idx, float v0, float v1) {
  if (dt == OUT_BF16) {
    *reinterpret_cast<__nv_bfloat162*>(reinterpret_cast<__nv_bfloat16*>(out) + idx) = __floats2bfloat162_rn(v0, v1);
  } else if (dt == OUT_F16) {
    *reinterpret_cast<__half2*>(reinterpret_cast<__half*>(out) + idx) = __floats2half2_rn(v0, v1);
  } else {
    *reinterpret_cast<float2*>(reinterpret_cast<float*>(out) + idx) = make_float2(v0, v1);
  }
}
// Four consecutive outputs (idx a multiple of 4, 16-byte aligned rows).
FQ_DEV void store4(void* out, int dt, size_t idx, float v0, float v1, float v2, float v3) {
  if (dt == OUT_F32) {
    *reinterpret_cast<float4*>(reinterpret_cast<float*>(out) + idx) = make_float4(v0, v1, v2, v3);
  } else {
    uint32_t u[2];
    if (dt == OUT_BF16) {
      __nv_bfloat162 h0 = __floats2bfloat162_rn(v0, v1), h1 = __floats2bfloat162_rn(v2, v3);
      u[0] = *reinterpret_cast<uint32_t*>(&h0);
      u[1] = *reinterpret_cast<uint32_t*>(&h1);
    } else {
      __half2 h0 = __floats2half2_rn(v0, v1), h1 = __floats2half2_rn(v2, v3);
      u[0] = *reinterpret_cast<uint32_t*>(&h0);
      u[1] = *reinterpret_cast<uint32_t*>(&h1);
    }
    *reinterpret_cast<uint2*>(reinterpret_cast<char*>(out) + idx * 2) = make_uint2(u[0], u[1]);
  }
}
// Eight consecutive outputs (idx a multiple of 8, 16-byte aligned rows).
FQ_DEV void store8(void* out, int dt, size_t idx, const float (&v)[8]) {
  if (dt == OUT_F32) {
    float4* p = reinterpret_cast<float4*>(reinterpret_cast<float*>(out) + idx);
    p[0] = make_float4(v[0], v[1], v[2], v[3]);
    p[1] = make_float4(v[4], v[5], v[6], v[7]);
  } else {
    uint32_t u[4];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      if (dt == OUT_BF16) {
        __nv_bfloat162 h = __floats2bfloat162_rn(v[2 * i], v[2 * i + 1]);
        u[i] = *reinterpret_cast<uint32_t*>(&h);
      } else {
        __half2 h = __floats2half2_rn(v[2 * i], v[2 * i + 1]);
        u[i] = *reinterpret_cast<uint32_t*>(&h);
      }
    }
    char* base = reinterpret_cast<char*>(out) + idx * 2;
    *reinterpret_cast<uint4*>(base) = make_uint4(u[0], u[1], u[2], u[3]);
  }
}

// Raise a kernel's dynamic shared-memory limit once per device (host side; not a stream
// operation, so the first call should happen outside CUDA-graph capture -- warm-up does it).
template <typename Tag = void>
inline cudaError_t set_smem_once_impl(const void* func, int bytes, unsigned& mask) {
  int dev = 0;
  cudaError_t e = cudaGetDevice(&dev);
  if (e != cudaSuccess) return e;
  const unsigned bit = 1u << (dev & 31);
  if (mask & bit) return cudaSuccess;
  e = cudaFuncSetAttribute(func, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes);
  if (e == cudaSuccess) mask |= bit;
  return e;
}

// Launch configuration, with programmatic dependent launch (PDL) enabled when asked. ``attr`` is
// caller-owned storage for one attribute and must outlive the cudaLaunchKernelEx call.
inline cudaLaunchConfig_t launch_config(dim3 grid, dim3 block, size_t smem, cudaStream_t stream, bool pdl,
                                        cudaLaunchAttribute* attr) {
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = grid;
  cfg.blockDim = block;
  cfg.dynamicSmemBytes = smem;
  cfg.stream = stream;
  cfg.attrs = attr;
  cfg.numAttrs = 0;
  if (pdl) {
    attr[0].id = cudaLaunchAttributeProgrammaticStreamSerialization;
    attr[0].val.programmaticStreamSerializationAllowed = 1;
    cfg.numAttrs = 1;
  }
  return cfg;
}

}  // namespace fqk

#define set_smem_once(func, bytes) \
  ([&]() { static unsigned mask_ = 0; return ::fqk::set_smem_once_impl<>(func, bytes, mask_); }())
