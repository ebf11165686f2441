// The runtime prologue's arithmetic (Algorithm 1, eq. quant) on one thread's 8-element segments of
// a token row, shared by the prologue kernel (prologue.cu, one CTA per row) and the register-A
// GEMM's fused form (gemm_wgmma.cu, the GEMM's own CTAs quantize the rows before they use them).
// One definition, so both give the same bits: u = x * inv_s (fused into the load), z = R u with
// the normalized block FWHT (stages h = 1, 2, ..., beta/2 in that order, then * beta^-1/2), the
// per-token absmax, delta_t = (r * amax) / q, codes = clamp(rint(z / delta_t), -q, q); a zero
// token gives delta_t = 0 and zero codes. Every multiply/add is an explicit round-to-nearest
// intrinsic (no FMA contraction), each quotient z / delta_t is the correctly rounded one
// (div_by_row_delta, or __fdiv_rn) and the rounding is half-to-even (code_byte_bits, or
// __float2int_rn): bit-identical to fq.quant.site_prologue.
//
// Thread i of a group of NTH owns the segments i, i + NTH, i + 2 NTH, ... (NTH a multiple of 32).
// Stages h < 8 run inside a thread, stages 8 <= h < beta (beta <= 256) across lanes by __shfl_xor
// (a segment's partner for stage h is segment ^ (h / 8), always in the same warp).
#pragma once

#include "common.cuh"

namespace fqk {

template <typename T>
FQ_DEV void load8(const T* p, float (&v)[8]);
template <>
FQ_DEV void load8<float>(const float* p, float (&v)[8]) {
  const float4 a = __ldg(reinterpret_cast<const float4*>(p));
  const float4 b = __ldg(reinterpret_cast<const float4*>(p) + 1);
  v[0] = a.x; v[1] = a.y; v[2] = a.z; v[3] = a.w; v[4] = b.x; v[5] = b.y; v[6] = b.z; v[7] = b.w;
}
template <>
FQ_DEV void load8<__nv_bfloat16>(const __nv_bfloat16* p, float (&v)[8]) {
  const uint4 a = __ldg(reinterpret_cast<const uint4*>(p));
  const uint32_t w[4] = {a.x, a.y, a.z, a.w};
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    // bf16 -> f32 is exact: the bits move to the top half.
    v[2 * i] = __uint_as_float(w[i] << 16);
    v[2 * i + 1] = __uint_as_float(w[i] & 0xFFFF0000u);
  }
}
template <>
FQ_DEV void load8<__half>(const __half* p, float (&v)[8]) {
  const uint4 a = __ldg(reinterpret_cast<const uint4*>(p));
  const uint32_t w[4] = {a.x, a.y, a.z, a.w};
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    const __half2 h = *reinterpret_cast<const __half2*>(&w[i]);
    const float2 f = __half22float2(h);
    v[2 * i] = f.x;
    v[2 * i + 1] = f.y;
  }
}
template <typename T>
FQ_DEV float load1(const T* p);
template <> FQ_DEV float load1<float>(const float* p) { return *p; }
template <> FQ_DEV float load1<__nv_bfloat16>(const __nv_bfloat16* p) { return __bfloat162float(*p); }
template <> FQ_DEV float load1<__half>(const __half* p) { return __half2float(*p); }

// Quotient RN(v / d) for one row's d, from the row's correctly rounded reciprocal y = RN(1 / d):
// q0 = RN(v y) is within 1.5 ulp of v / d; one correction q1 = RN(q0 + RN(v - d q0) y) makes it
// faithful, so the next residual v - d q1 is exact, and the last step RN(q1 + (v - d q1) y) is the
// correctly rounded quotient (Markstein's theorem: y within half an ulp of 1/d, q1 within one ulp
// of v/d). The same sequence as the fast path of IEEE division, with the reciprocal computed once
// per row instead of once per element. It needs no overflow and no underflow: the caller takes it
// only for 2^-90 <= d <= 2^90 (and a clip ratio >= 2^-60, so |v / d| <= q / r stays far from
// overflow), where a quotient of at least 2^-10 has v, y, the quotients and the residuals all in
// the normal range, and a smaller one gives code 0 whichever way it rounds.
FQ_DEV float div_by_row_delta(float v, float d, float y) {
  const float q0 = __fmul_rn(v, y);
  const float q1 = __fmaf_rn(__fmaf_rn(-d, q0, v), y, q0);
  return __fmaf_rn(__fmaf_rn(-d, q1, v), y, q1);
}

// The code clamp(rint(x), -q, q) as the low byte of a float's bits: clamping first changes
// nothing (q is an integer and rint is monotone), and for |x| <= 2^22 the sum x + 1.5 * 2^23 is
// rounded to the integer nearest x, ties to even (the ulp there is 1 and 1.5 * 2^23 is even), its
// bits 0x4B400000 + rint(x); q <= 127, so the low byte is the two's-complement code.
FQ_DEV uint32_t code_byte_bits(float x, float qf) {
  return __float_as_uint(__fadd_rn(fminf(fmaxf(x, -qf), qf), 12582912.0f));
}

// How many of a thread's SEG segments (tid, tid + NTH, ... of 8 channels) hold channels of the row
// for some lane of its warp: the same for the whole warp (the shuffle stages need every lane), and
// the segments after them (all lanes past K) are left out of every step below, which would only
// have carried zeros through them.
FQ_DEV int pro_live_segments(int K, int tid, int NTH, int SEG) {
  const int segs = (K + 7) / 8, w0 = tid & ~31;
  return segs <= w0 ? 0 : min(SEG, (segs - w0 + NTH - 1) / NTH);
}

// u = x * inv_s for this thread's SEG segments of the row xr (zeros past K).
template <typename T, int SEG>
FQ_DEV void pro_load(const T* __restrict__ xr, const float* __restrict__ inv_scale, int K, int vec_ok, int tid,
                     int NTH, int live, float (&v)[SEG][8]) {
#pragma unroll
  for (int s = 0; s < SEG; ++s) {
    const int c0 = (tid + s * NTH) * 8;
    if (s >= live) {
#pragma unroll
      for (int i = 0; i < 8; ++i) v[s][i] = 0.f;
    } else if (vec_ok && c0 + 8 <= K) {
      load8<T>(xr + c0, v[s]);
      if (inv_scale != nullptr) {
        float sc[8];
        load8<float>(inv_scale + c0, sc);
#pragma unroll
        for (int i = 0; i < 8; ++i) v[s][i] = __fmul_rn(v[s][i], sc[i]);
      }
    } else {
#pragma unroll
      for (int i = 0; i < 8; ++i) {
        const int c = c0 + i;
        float u = 0.f;
        if (c < K) {
          u = load1<T>(xr + c);
          if (inv_scale != nullptr) u = __fmul_rn(u, inv_scale[c]);
        }
        v[s][i] = u;
      }
    }
  }
}

// z = R u in place (beta > 0), and the absmax of this thread's values (exact); live segments only.
template <int SEG>
FQ_DEV float pro_rotate_amax(float (&v)[SEG][8], int beta, float norm, int lane, int live) {
  if (beta > 0) {
    // Butterfly stages h = 1, 2, 4 inside the thread.
#pragma unroll
    for (int h = 1; h < 8; h *= 2) {
      if (h < beta) {
#pragma unroll
        for (int s = 0; s < SEG; ++s)
          if (s < live)
#pragma unroll
            for (int i = 0; i < 8; ++i)
              if ((i & h) == 0) {
                const float a = v[s][i], b = v[s][i + h];
                v[s][i] = __fadd_rn(a, b);
                v[s][i + h] = __fsub_rn(a, b);
              }
      }
    }
    // Stages h = 8 .. beta/2 across lanes: lane ^ (h/8) holds the partner segment.
#pragma unroll
    for (int m = 1; m < 32; m *= 2) {
      if (8 * m < beta) {
        // lower element: a + b = own + partner; upper element: a - b = partner - own. Both are
        // fma(+-1, own, partner): the product is exact, so the single rounding equals the add's.
        const float sgn = (lane & m) ? -1.f : 1.f;
#pragma unroll
        for (int s = 0; s < SEG; ++s)
          if (s < live)
#pragma unroll
            for (int i = 0; i < 8; ++i) {
              const float p = __shfl_xor_sync(0xffffffffu, v[s][i], m);
              v[s][i] = __fmaf_rn(sgn, v[s][i], p);
            }
      }
    }
#pragma unroll
    for (int s = 0; s < SEG; ++s)
      if (s < live)
#pragma unroll
        for (int i = 0; i < 8; ++i) v[s][i] = __fmul_rn(v[s][i], norm);
  }
  float amax = 0.f;
#pragma unroll
  for (int s = 0; s < SEG; ++s)
    if (s < live)
#pragma unroll
      for (int i = 0; i < 8; ++i) amax = fmaxf(amax, fabsf(v[s][i]));
  return amax;
}

// delta_t of a row from its absmax.
FQ_DEV float pro_delta(float amax, int q, float clip, int use_clip) {
  const float ar = use_clip ? __fmul_rn(amax, clip) : amax;
  return __fdiv_rn(ar, static_cast<float>(q));
}

// codes = clamp(rint(z / d), -q, q) of this thread's live segments, stored to the row cr.
template <int SEG>
FQ_DEV void pro_store_codes(const float (&v)[SEG][8], float d, int q, float clip, int use_clip, int8_t* __restrict__ cr,
                            int K, int vec_ok, int tid, int NTH, int live) {
  // The row's quotients from one reciprocal where that is exact (div_by_row_delta), by IEEE
  // division otherwise (tiny or huge rows; d = 0 gives zero codes, the zero-token rule).
  const bool fast = d >= 0x1p-90f && d <= 0x1p90f && (!use_clip || clip >= 0x1p-60f);
  const bool nonzero = d > 0.f;
  const float y = fast ? __frcp_rn(d) : 0.f;
  const float qf = static_cast<float>(q);
#pragma unroll
  for (int s = 0; s < SEG; ++s) {
    if (s >= live) break;  // warp-uniform: no lane of the warp has channels there
    const int c0 = (tid + s * NTH) * 8;
    uint32_t packed[2];
    if (fast) {
      // codes in the low bytes of code_byte_bits, gathered four to a word by byte permutes
#pragma unroll
      for (int j = 0; j < 2; ++j) {
        uint32_t b[4];
#pragma unroll
        for (int i = 0; i < 4; ++i) b[i] = code_byte_bits(div_by_row_delta(v[s][4 * j + i], d, y), qf);
        packed[j] = __byte_perm(__byte_perm(b[0], b[1], 0x0040), __byte_perm(b[2], b[3], 0x0040), 0x5410);
      }
    } else {
      packed[0] = packed[1] = 0u;
#pragma unroll
      for (int i = 0; i < 8; ++i) {
        int c = 0;
        if (nonzero) {
          c = __float2int_rn(__fdiv_rn(v[s][i], d));
          c = min(max(c, -q), q);
        }
        packed[i >> 2] |= (static_cast<uint32_t>(c) & 0xFFu) << (8 * (i & 3));
      }
    }
    if (vec_ok && c0 + 8 <= K) {
      *reinterpret_cast<uint2*>(cr + c0) = make_uint2(packed[0], packed[1]);
    } else {
#pragma unroll
      for (int i = 0; i < 8; ++i)
        if (c0 + i < K) cr[c0 + i] = static_cast<int8_t>((packed[i >> 2] >> (8 * (i & 3))) & 0xFF);
    }
  }
}

}  // namespace fqk
