// Small-M GEMMs (M <= 64 tokens per CTA; larger M tiles over 64-token groups):
//   W4A4 / W8A8: y = s_j * delta_t * (sum_c qW_jc qA_tc) + b_j   (eq. integer, int32 accumulate)
//   W4A16      : y = s_j * (sum_c qW_jc x_tc) + b_j              (weight-only INT4, fp32 accumulate)
//
// Orientation: weights are the MMA's A operand (16 output channels per m16 tile) and tokens its
// N operand (8 tokens per n8 tile), so a 16-token batch wastes nothing.
//
// Work split: a CTA of 8 warps owns 16 * RT weight rows (RT = 1, 2, 4) and the tokens of its
// group; its warps split K (KS = 8 / RT slices): warp (rt, ks) computes row tile rt on the ks-th
// 128-channel chunk of every stage. A stage therefore reads, per weight row, KS contiguous
// chunks (512 B of INT4 for RT = 1), which keeps the weight stream long and contiguous. The
// slices are reduced through shared memory. Optional split-K across CTAs (`split` > 1): each CTA
// writes its int32 partial tile to a workspace, and the last CTA of the tile (an atomic ticket
// counter, reset by that CTA) sums the partials and applies the epilogue.
// Weights and activations stream through a STAGES-deep cp.async ring; the weight loads of the
// first stages are issued before griddepcontrol.wait (programmatic dependent launch), so they
// overlap the prologue kernel that produces the activation codes.
//
// K order inside a 128-channel chunk: the sum over K is order-free, so thread t of a quad owns
// channels [32t, 32t + 32) of the chunk for both operands (one 16-byte load of INT4 weights per
// row, two of int8 codes per token) and the MMA k-slots are assigned to them consistently:
//   s8 m16n8k32, step s = 0..3, register r = 0/1  <->  channels 32t + 8s + 4r + [0, 4)
//   s4 m16n8k64, step s = 0..1, register r = 0/1  <->  channels 32t + 16s + 8r + [0, 8)
//   bf16 m16n8k16, step s = 2w + h, register r     <->  channels {32t + 8w + 2h + r, +4}
// INT4 -> int8 on sm_90: each code is moved to the high nibble of its byte (value 16 * code), two
// byte permutes restore channel order, and the int32 sum is shifted right by 4 (exact).
#include <utility>

#include "api.h"
#include "common.cuh"

namespace fqk {
namespace {

constexpr int BK = 128;
constexpr int kResidentSmemMax = 220 * 1024;  // one CTA per SM at most, within the 227 KB opt-in
constexpr int THREADS = 256;
constexpr int WARPS = 8;

enum Mode : int { W4A4_S8 = 0, W4A4_S4 = 1, W8A8 = 2, W4A16 = 3 };

template <int MODE, int NT, int RT>
struct Tr {
  static constexpr int KS = WARPS / RT;                       // K slices per stage
  static constexpr int BM = 16 * RT;                          // weight rows per CTA
  static constexpr int WBITS = (MODE == W8A8) ? 8 : 4;
  static constexpr int AROW = WBITS == 4 ? 64 : 128;          // weight bytes per row and chunk
  static constexpr int ASTRIDE = WBITS == 4 ? 64 : 144;       // smem row stride (conflict-free)
  static constexpr int A_SLICE = BM * ASTRIDE;
  static constexpr int A_BYTES = KS * A_SLICE;
  static constexpr int BROW = (MODE == W4A16) ? 256 : 128;    // activation bytes per token and chunk
  static constexpr int BSTRIDE = BROW + 16;
  static constexpr int B_SLICE = NT * 8 * BSTRIDE;
  static constexpr int B_BYTES = KS * B_SLICE;
  static constexpr int STAGE_BYTES = A_BYTES + B_BYTES;
  static constexpr int S0 = (108 * 1024) / STAGE_BYTES;      // two CTAs per SM
  static constexpr int STAGES = S0 > 6 ? 6 : (S0 < 2 ? 2 : S0);
  static constexpr int RS = BM + 4;                           // reduction row stride (words)
  static constexpr int RED_BYTES = KS * NT * 8 * RS * 4;
  static constexpr int SMEM = (STAGES * STAGE_BYTES > RED_BYTES) ? STAGES * STAGE_BYTES : RED_BYTES;
  static constexpr int AP = AROW / 16, BP = BROW / 16;
  static constexpr int A_PIECES = BM * KS * AP;
  static constexpr int B_PIECES = NT * 8 * KS * BP;
  static_assert(A_PIECES % THREADS == 0 && B_PIECES % THREADS == 0, "piece counts");
};

// The weight slices of one stage into a ring slot: KS chunks (chunk0 .. chunk0 + KS - 1, those
// at or past chunk_end zero-filled) of the BM rows from n0, in the [ks][row][ASTRIDE] layout.
template <typename C>
FQ_DEV void load_weight_slices(uint32_t dst0, const uint8_t* W, size_t wrow, int n0, int chunk0, int chunk_end,
                               int N, int K, int tid) {
#pragma unroll
  for (int i0 = 0; i0 < C::A_PIECES; i0 += THREADS) {
    const int i = i0 + tid;
    const int p = i % C::AP, kk = (i / C::AP) % C::KS, r = i / (C::AP * C::KS);
    const int chunk = chunk0 + kk;
    const int n = n0 + r;
    const int kch = chunk * BK + p * (C::WBITS == 4 ? 32 : 16);
    const bool ok = (chunk < chunk_end) && (n < N) && (kch < K);
    const uint8_t* src = ok ? W + n * wrow + static_cast<size_t>(chunk) * C::AROW + p * 16 : W;
    cp_async16(dst0 + kk * C::A_SLICE + r * C::ASTRIDE + p * 16, src, ok);
  }
}

// Lean stage issue (kind 9). The 16-byte pieces one thread copies per stage (piece j at
// i = j * THREADS + tid of load_weight_slices / load_B) all have the same channel piece p and K
// slice kk, and their rows step by RSTEP = THREADS / (P * KS). So a thread needs, per operand,
// one global pointer, one shared-memory offset, its last valid local chunk and the validity of
// each piece's row, all computed once; a stage adds its chunk offset to the pointer and compares
// its chunk index. The same bytes land in the same places as through the generic loaders.
template <int P, int KS, int PER, int CHUNK_BYTES, int SLICE, int STRIDE>
struct CopyPlan {
  static_assert(THREADS % (P * KS) == 0, "a thread's pieces share p and kk");
  static constexpr int RSTEP = THREADS / (P * KS);
  static_assert(PER >= 1 && PER <= 32, "pieces per thread");
  const uint8_t* src;  // piece 0 at the CTA's first chunk
  const uint8_t* safe; // any valid address: the source of a zero-filled piece
  size_t row_step;     // RSTEP rows of the global matrix, in bytes
  uint32_t dst;        // piece 0's offset inside a ring slot
  int lim;             // piece valid at local stage st iff st * KS < lim (K tail, CTA range, kk)
  uint32_t rows_ok;    // bit j: piece j's row exists

  // rows from row0 (rows_left of them exist), row_bytes apart; chunks [c_begin, c_begin + nchunks)
  // of KC; a piece covers piece_ch channels of K.
  FQ_DEV CopyPlan(const uint8_t* base, size_t row_bytes, int row0, int rows_left, int c_begin, int nchunks, int KC,
                  int K, int piece_ch, int tid) {
    const int p = tid % P, kk = (tid / P) % KS, r0 = tid / (P * KS);
    src = base + static_cast<size_t>(row0 + r0) * row_bytes + static_cast<size_t>(c_begin + kk) * CHUNK_BYTES + p * 16;
    safe = base;
    row_step = static_cast<size_t>(RSTEP) * row_bytes;
    dst = static_cast<uint32_t>(kk * SLICE + r0 * STRIDE + p * 16);
    // only the matrix's last chunk can end before a piece: valid local chunks are cl < nchunks,
    // less the last one where it is the matrix's last and this piece starts past K
    const bool tail_out = (c_begin + nchunks == KC) && ((KC - 1) * BK + p * piece_ch >= K);
    lim = nchunks - (tail_out ? 1 : 0) - kk;
    rows_ok = 0;
#pragma unroll
    for (int j = 0; j < PER; ++j) rows_ok |= (r0 + j * RSTEP < rows_left ? 1u : 0u) << j;
  }

  FQ_DEV void issue(uint32_t slot, int st) const {
    const bool stage_ok = st * KS < lim;
    const uint8_t* q = src + static_cast<size_t>(st) * (KS * CHUNK_BYTES);
#pragma unroll
    for (int j = 0; j < PER; ++j) {
      const bool ok = stage_ok && ((rows_ok >> j) & 1u);
      cp_async16(slot + dst + j * RSTEP * STRIDE, ok ? q : safe, ok);
      q += row_step;
    }
  }
};

// A warp's partial tile (its K slice `ks`, row tile `rt`) -> shared memory [ks][token][row].
template <typename C, int NT, typename Acc>
FQ_DEV void write_partials(Acc* red, const Acc (&acc)[NT][4], int ks, int rt, int gq, int tq) {
  Acc* rk = red + ks * (NT * 8 * C::RS);
  const int row = rt * 16 + gq;
#pragma unroll
  for (int j = 0; j < NT; ++j) {
    const int tok = j * 8 + 2 * tq;
    rk[tok * C::RS + row] = acc[j][0];
    rk[(tok + 1) * C::RS + row] = acc[j][1];
    rk[tok * C::RS + row + 8] = acc[j][2];
    rk[(tok + 1) * C::RS + row + 8] = acc[j][3];
  }
}

// Sum over the K slices of 8 consecutive rows (row group rg) of token tok.
template <typename C, int NT, typename Acc>
FQ_DEV void sum_partials(const Acc* red, int tok, int rg, Acc (&sum)[8]) {
#pragma unroll
  for (int i = 0; i < 8; ++i) sum[i] = 0;
#pragma unroll
  for (int k2 = 0; k2 < C::KS; ++k2) {
    const Acc* p = red + k2 * (NT * 8 * C::RS) + tok * C::RS + rg * 8;
#pragma unroll
    for (int i = 0; i < 8; ++i) sum[i] += p[i];
  }
}

// Epilogue of 8 consecutive output channels n .. n+7 of token m (eq. integer / W4A16).
template <int MODE, typename Acc>
FQ_DEV void store_tile_row8(const GemmArgs& g, int m, int n, const Acc (&sum)[8], bool has_bias, bool vec) {
  const int M = g.M, N = g.N;
  if (m >= M || n >= N) return;
  float y[8];
  if constexpr (MODE == W4A16) {
#pragma unroll
    for (int i = 0; i < 8; ++i) {
      const int nn = min(n + i, N - 1);
      const float yy = __fmul_rn(sum[i], g.w_scale[nn]);
      y[i] = has_bias ? __fadd_rn(yy, g.bias[nn]) : yy;
    }
  } else {
    const float d = g.delta[m];
#pragma unroll
    for (int i = 0; i < 8; ++i) {
      const int nn = min(n + i, N - 1);
      const int acc_i = (MODE == W4A4_S8) ? (sum[i] >> 4) : sum[i];
      y[i] = epi_int(acc_i, d, g.w_scale[nn], has_bias ? g.bias[nn] : 0.f, has_bias);
    }
  }
  const size_t o = static_cast<size_t>(m) * N + n;
  if (vec && n + 8 <= N) {
    store8(g.out, g.out_dtype, o, y);
  } else {
#pragma unroll
    for (int i = 0; i < 8; ++i)
      if (n + i < N) store1(g.out, g.out_dtype, o + i, y[i]);
  }
}

// One 128-channel chunk of the integer modes: weight rows `row`, `row + 8` of the slice at `As`
// (row stride `astride`) against the NT token tiles of the slice at `Bs` (row stride `bstride`),
// with the k-slot assignment of the header comment.
template <int MODE, int NT>
FQ_DEV void mma_chunk_int(int (&acc)[NT][4], uint32_t As, uint32_t Bs, int row, int gq, int tq, int astride,
                          int bstride) {
  constexpr int NSTEP = (MODE == W4A4_S4) ? 2 : 4;
  uint32_t a[NSTEP][4];
  if constexpr (MODE == W8A8) {
    const uint32_t pg = As + row * astride + tq * 32, ph = As + (row + 8) * astride + tq * 32;
    const uint4 g0 = lds128(pg), g1 = lds128(pg + 16), h0 = lds128(ph), h1 = lds128(ph + 16);
    const uint32_t ug[8] = {g0.x, g0.y, g0.z, g0.w, g1.x, g1.y, g1.z, g1.w};
    const uint32_t uh[8] = {h0.x, h0.y, h0.z, h0.w, h1.x, h1.y, h1.z, h1.w};
#pragma unroll
    for (int s = 0; s < 4; ++s) {
      a[s][0] = ug[2 * s];
      a[s][1] = uh[2 * s];
      a[s][2] = ug[2 * s + 1];
      a[s][3] = uh[2 * s + 1];
    }
  } else {
    const uint4 wg = lds128(As + row * astride + tq * 16);
    const uint4 wh = lds128(As + (row + 8) * astride + tq * 16);
    const uint32_t ug[4] = {wg.x, wg.y, wg.z, wg.w};
    const uint32_t uh[4] = {wh.x, wh.y, wh.z, wh.w};
    if constexpr (MODE == W4A4_S8) {
#pragma unroll
      for (int s = 0; s < 4; ++s) {
        unpack8_x16(ug[s], a[s][0], a[s][2]);
        unpack8_x16(uh[s], a[s][1], a[s][3]);
      }
    } else {
#pragma unroll
      for (int s = 0; s < 2; ++s) {
        a[s][0] = ug[2 * s];
        a[s][1] = uh[2 * s];
        a[s][2] = ug[2 * s + 1];
        a[s][3] = uh[2 * s + 1];
      }
    }
  }
#pragma unroll
  for (int j = 0; j < NT; ++j) {
    const uint32_t bb = Bs + (j * 8 + gq) * bstride + tq * 32;
    const uint4 v0 = lds128(bb), v1 = lds128(bb + 16);
    const uint32_t bw[8] = {v0.x, v0.y, v0.z, v0.w, v1.x, v1.y, v1.z, v1.w};
    if constexpr (MODE == W4A4_S4) {
#pragma unroll
      for (int s = 0; s < 2; ++s)
        mma_s4(acc[j], a[s][0], a[s][1], a[s][2], a[s][3], pack8_s4(bw[4 * s], bw[4 * s + 1]),
               pack8_s4(bw[4 * s + 2], bw[4 * s + 3]));
    } else {
#pragma unroll
      for (int s = 0; s < 4; ++s) mma_s8(acc[j], a[s][0], a[s][1], a[s][2], a[s][3], bw[2 * s], bw[2 * s + 1]);
    }
  }
}

// INT8 weights in the lean kernel: one 128-channel chunk through ldmatrix, which delivers each
// MMA's A fragment {a0, a1, a2, a3} and B fragment {b0, b1} in register order (the 16-byte shared
// loads of mma_chunk_int leave rows g and g + 8 in separate register quads, which costs four
// register moves per fragment). K-step s takes channels [32 s, 32 s + 32) of the chunk in the
// MMA's own k order for both operands; the integer sum is the same in any order.
// a_lane: this lane's ldmatrix row of the weight slice (row rt*16 + (lane & 7) + 8 ((lane >> 3) & 1),
// byte 16 (lane >> 4)); b_lane: its token row of tile 0 (token lane & 7, byte 16 (lane >> 3)).
FQ_DEV void ldsm_x4(uint32_t addr, uint32_t& r0, uint32_t& r1, uint32_t& r2, uint32_t& r3) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
               : "r"(addr));
}
template <int NT>
FQ_DEV void mma_chunk_s8_ldsm(int (&acc)[NT][4], uint32_t a_lane, uint32_t b_lane, int bstride) {
  uint32_t a[4][4];
#pragma unroll
  for (int s = 0; s < 4; ++s) ldsm_x4(a_lane + 32 * s, a[s][0], a[s][1], a[s][2], a[s][3]);
#pragma unroll
  for (int j = 0; j < NT; ++j) {
#pragma unroll
    for (int h = 0; h < 2; ++h) {  // k-steps 2h, 2h + 1: b0, b1 of each
      uint32_t b[4];
      ldsm_x4(b_lane + j * 8 * bstride + 64 * h, b[0], b[1], b[2], b[3]);
      mma_s8(acc[j], a[2 * h][0], a[2 * h][1], a[2 * h][2], a[2 * h][3], b[0], b[1]);
      mma_s8(acc[j], a[2 * h + 1][0], a[2 * h + 1][1], a[2 * h + 1][2], a[2 * h + 1][3], b[2], b[3]);
    }
  }
}

// One 128-channel chunk of W4A16: INT4 weight rows g, g + 8 (16 bytes of this thread at `Aw`, row
// g + 8 at Aw + 8 astride) against the NT token tiles of bf16/fp16 activations (this thread's 64
// bytes of token g of tile 0 at `Bx`, tile j at + 8 j bstride), with the k-slot assignment of the
// header comment; fp32 accumulation.
template <typename T16, int NT>
FQ_DEV void mma_chunk_w4a16(float (&acc)[NT][4], uint32_t Aw, uint32_t Bx, int astride, int bstride) {
  uint32_t a[8][4];
  {
    const uint4 wg = lds128(Aw);
    const uint4 wh = lds128(Aw + 8 * astride);
    const uint32_t ug[4] = {wg.x, wg.y, wg.z, wg.w};
    const uint32_t uh[4] = {wh.x, wh.y, wh.z, wh.w};
#pragma unroll
    for (int w = 0; w < 4; ++w)
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const int s = 2 * w + h;
        a[s][0] = int4pair_to_f16x2<T16>(ug[w] >> (4 * (2 * h)));
        a[s][1] = int4pair_to_f16x2<T16>(uh[w] >> (4 * (2 * h)));
        a[s][2] = int4pair_to_f16x2<T16>(ug[w] >> (4 * (2 * h + 1)));
        a[s][3] = int4pair_to_f16x2<T16>(uh[w] >> (4 * (2 * h + 1)));
      }
  }
#pragma unroll
  for (int j = 0; j < NT; ++j) {
    const uint32_t bb = Bx + j * 8 * bstride;
    uint32_t q[16];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const uint4 v = lds128(bb + 16 * i);
      q[4 * i] = v.x; q[4 * i + 1] = v.y; q[4 * i + 2] = v.z; q[4 * i + 3] = v.w;
    }
#pragma unroll
    for (int w = 0; w < 4; ++w)
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const int s = 2 * w + h;
        const uint32_t b0 = __byte_perm(q[4 * w + h], q[4 * w + 2 + h], 0x5410);
        const uint32_t b1 = __byte_perm(q[4 * w + h], q[4 * w + 2 + h], 0x7632);
        mma_16816<T16>(acc[j], a[s][0], a[s][1], a[s][2], a[s][3], b0, b1);
      }
  }
}

template <int MODE, typename T16, int NT, int RT, bool LEAN>
__global__ void __launch_bounds__(THREADS, 2) skinny_kernel(GemmArgs g, int split, int* __restrict__ ws,
                                                             int* __restrict__ ctr) {
  using C = Tr<MODE, NT, RT>;
  using Acc = typename std::conditional<MODE == W4A16, float, int>::type;
  constexpr int STAGES = C::STAGES;
  constexpr int KS = C::KS;
  extern __shared__ __align__(16) uint8_t smem[];
  __shared__ int s_last;

  const int tid = threadIdx.x;
  const int warp = tid >> 5, lane = tid & 31, gq = lane >> 2, tq = lane & 3;
  const int rt = warp % RT, ks = warp / RT;
  const int rank = blockIdx.x;  // K split index
  const int tile = blockIdx.z * gridDim.y + blockIdx.y;
  const int n0 = blockIdx.y * C::BM;
  const int m0 = blockIdx.z * NT * 8;
  const int M = g.M, N = g.N, K = g.K;
  const int KC = (K + BK - 1) / BK;
  const int c_begin = (rank * KC) / split;
  const int nchunks = ((rank + 1) * KC) / split - c_begin;
  const int nst = (nchunks + KS - 1) / KS;
  const size_t wrow = static_cast<size_t>(K) * C::WBITS / 8;
  const size_t brow = static_cast<size_t>(K) * C::BROW / BK;  // activation row bytes
  const uint8_t* W = reinterpret_cast<const uint8_t*>(g.w);
  const uint8_t* Bg = reinterpret_cast<const uint8_t*>(g.a);
  const uint32_t sbase = smem_u32(smem);

  auto load_A = [&](int slot, int st) {
    load_weight_slices<C>(sbase + slot * C::STAGE_BYTES, W, wrow, n0, c_begin + st * KS, c_begin + nchunks, N, K, tid);
  };
  auto load_B = [&](int slot, int st) {
    const uint32_t dst0 = sbase + slot * C::STAGE_BYTES + C::A_BYTES;
#pragma unroll
    for (int i0 = 0; i0 < C::B_PIECES; i0 += THREADS) {
      const int i = i0 + tid;
      const int p = i % C::BP, kk = (i / C::BP) % KS, r = i / (C::BP * KS);
      const int cl = st * KS + kk;
      const int chunk = c_begin + cl;
      const int m = m0 + r;
      const int kch = chunk * BK + p * (16 * BK / C::BROW);
      const bool ok = (cl < nchunks) && (m < M) && (kch < K);
      const uint8_t* src = ok ? Bg + m * brow + static_cast<size_t>(chunk) * C::BROW + p * 16 : Bg;
      cp_async16(dst0 + kk * C::B_SLICE + r * C::BSTRIDE + p * 16, src, ok);
    }
  };

  Acc acc[NT][4];
#pragma unroll
  for (int b = 0; b < NT; ++b)
#pragma unroll
    for (int c = 0; c < 4; ++c) acc[b][c] = 0;

  pdl_trigger();
  if constexpr (LEAN) {
    const CopyPlan<C::AP, KS, C::A_PIECES / THREADS, C::AROW, C::A_SLICE, C::ASTRIDE> pa(
        W, wrow, n0, N - n0, c_begin, nchunks, KC, K, C::WBITS == 4 ? 32 : 16, tid);
    const CopyPlan<C::BP, KS, C::B_PIECES / THREADS, C::BROW, C::B_SLICE, C::BSTRIDE> pb(
        Bg, brow, m0, M - m0, c_begin, nchunks, KC, K, 16 * BK / C::BROW, tid);
#pragma unroll
    for (int s = 0; s < STAGES - 1; ++s) {  // weights first: they do not depend on the preceding kernel
      if (s < nst) pa.issue(sbase + s * C::STAGE_BYTES, s);
      cp_async_commit();
    }
    pdl_wait();
#pragma unroll
    for (int s = 0; s < STAGES - 1; ++s) {
      if (s < nst) pb.issue(sbase + s * C::STAGE_BYTES + C::A_BYTES, s);
      cp_async_commit();
    }
    // this thread's operand offsets inside a slot (the chunk functions then add only constants)
    uint32_t a_off, b_off;
    if constexpr (MODE == W8A8) {  // ldmatrix rows (mma_chunk_s8_ldsm)
      a_off = ks * C::A_SLICE + (rt * 16 + (lane & 7) + 8 * ((lane >> 3) & 1)) * C::ASTRIDE + 16 * (lane >> 4);
      b_off = C::A_BYTES + ks * C::B_SLICE + (lane & 7) * C::BSTRIDE + 16 * (lane >> 3);
    } else {  // 32 channels of one token per thread: 32 bytes of codes, 64 of bf16/fp16 (W4A16)
      a_off = ks * C::A_SLICE + (rt * 16 + gq) * C::ASTRIDE + tq * 16;
      b_off = C::A_BYTES + ks * C::B_SLICE + gq * C::BSTRIDE + tq * (C::BROW / 4);
    }
    uint32_t cur = sbase, nxt = sbase + (STAGES - 1) * C::STAGE_BYTES;  // slots of stages it, it + STAGES - 1
    const uint32_t last = sbase + (STAGES - 1) * C::STAGE_BYTES;
    for (int it = 0; it < nst; ++it) {
      cp_async_wait<STAGES - 2>();
      __syncthreads();
      const int nx = it + STAGES - 1;
      if (nx < nst) {
        pa.issue(nxt, nx);
        pb.issue(nxt + C::A_BYTES, nx);
      }
      cp_async_commit();
      if (it * KS + ks < nchunks) {  // warp-uniform: this slice has a chunk in this stage
        if constexpr (MODE == W8A8) mma_chunk_s8_ldsm<NT>(acc, cur + a_off, cur + b_off, C::BSTRIDE);
        else if constexpr (MODE == W4A16) mma_chunk_w4a16<T16, NT>(acc, cur + a_off, cur + b_off, C::ASTRIDE, C::BSTRIDE);
        else mma_chunk_int<MODE, NT>(acc, cur + a_off, cur + b_off, 0, 0, 0, C::ASTRIDE, C::BSTRIDE);
      }
      cur = cur == last ? sbase : cur + C::STAGE_BYTES;
      nxt = nxt == last ? sbase : nxt + C::STAGE_BYTES;
    }
  } else {
  // Weights first: they do not depend on the preceding kernel.
#pragma unroll
  for (int s = 0; s < STAGES - 1; ++s) {
    if (s < nst) load_A(s, s);
    cp_async_commit();
  }
  pdl_wait();
#pragma unroll
  for (int s = 0; s < STAGES - 1; ++s) {
    if (s < nst) load_B(s, s);
    cp_async_commit();
  }

  for (int it = 0; it < nst; ++it) {
    cp_async_wait<STAGES - 2>();
    __syncthreads();
    {
      const int nx = it + STAGES - 1;
      if (nx < nst) {
        load_A(nx % STAGES, nx);
        load_B(nx % STAGES, nx);
      }
      cp_async_commit();
    }
    if (it * KS + ks >= nchunks) continue;  // warp-uniform: this slice has no chunk in this stage
    const uint32_t slot = sbase + (it % STAGES) * C::STAGE_BYTES;
    const uint32_t As = slot + ks * C::A_SLICE;
    const uint32_t Bs = slot + C::A_BYTES + ks * C::B_SLICE;
    const int row = rt * 16 + gq;

    if constexpr (MODE == W4A16) {
      mma_chunk_w4a16<T16, NT>(acc, As + row * C::ASTRIDE + tq * 16, Bs + gq * C::BSTRIDE + tq * (C::BROW / 4),
                               C::ASTRIDE, C::BSTRIDE);
    } else {
      mma_chunk_int<MODE, NT>(acc, As, Bs, row, gq, tq, C::ASTRIDE, C::BSTRIDE);
    }
  }
  }

  // ---- per-slice partial tiles -> shared memory [ks][token][row], reduced over ks -------------
  cp_async_wait<0>();
  __syncthreads();
  Acc* red = reinterpret_cast<Acc*>(smem);
  write_partials<C, NT>(red, acc, ks, rt, gq, tq);
  __syncthreads();

  constexpr int RG = C::BM / 8;
  constexpr int NTASK = NT * 8 * RG;
  const bool has_bias = g.bias != nullptr;
  const bool vec = (N % 8 == 0) && ((reinterpret_cast<uintptr_t>(g.out) & 15) == 0);

  auto epilogue = [&](int tok, int rg, const Acc (&sum)[8]) {
    store_tile_row8<MODE>(g, m0 + tok, n0 + rg * 8, sum, has_bias, vec);
  };

  if (split == 1) {
    for (int task = tid; task < NTASK; task += THREADS) {
      const int tok = task / RG, rg = task % RG;
      Acc sum[8];
      sum_partials<C, NT>(red, tok, rg, sum);
      epilogue(tok, rg, sum);
    }
    return;
  }

  // ---- split-K across CTAs: partial -> workspace, the last CTA of the tile finishes ---------
  constexpr int TILE_WORDS = NT * 8 * C::BM;
  Acc* wsp = reinterpret_cast<Acc*>(ws) + (static_cast<size_t>(tile) * split + rank) * TILE_WORDS;
  for (int task = tid; task < NTASK; task += THREADS) {
    const int tok = task / RG, rg = task % RG;
    Acc sum[8];
    sum_partials<C, NT>(red, tok, rg, sum);
    int u[8];
#pragma unroll
    for (int i = 0; i < 8; ++i) u[i] = *reinterpret_cast<const int*>(&sum[i]);  // float partials travel as bits
    int4* dst = reinterpret_cast<int4*>(wsp + tok * C::BM + rg * 8);
    dst[0] = make_int4(u[0], u[1], u[2], u[3]);
    dst[1] = make_int4(u[4], u[5], u[6], u[7]);
  }
  __threadfence();
  __syncthreads();
  if (tid == 0) s_last = (atomicAdd(ctr + tile, 1) == split - 1) ? 1 : 0;
  __syncthreads();
  if (!s_last) return;
  __threadfence();
  const Acc* wst = reinterpret_cast<const Acc*>(ws) + static_cast<size_t>(tile) * split * TILE_WORDS;
  for (int task = tid; task < NTASK; task += THREADS) {
    const int tok = task / RG, rg = task % RG;
    Acc sum[8];
#pragma unroll
    for (int i = 0; i < 8; ++i) sum[i] = 0;
    for (int r = 0; r < split; ++r) {
      const int4* src = reinterpret_cast<const int4*>(wst + static_cast<size_t>(r) * TILE_WORDS + tok * C::BM + rg * 8);
      const int4 u0 = __ldcg(src), u1 = __ldcg(src + 1);
      const int u[8] = {u0.x, u0.y, u0.z, u0.w, u1.x, u1.y, u1.z, u1.w};
#pragma unroll
      for (int i = 0; i < 8; ++i) sum[i] += *reinterpret_cast<const Acc*>(&u[i]);
    }
    epilogue(tok, rg, sum);
  }
  if (tid == 0) ctr[tile] = 0;  // ready for the next launch
}

// ---------------------------------------------------------------------------------------------
// Resident-activation variant (integer modes, one token group of up to 64 tokens, no split-K):
// a CTA loads its tokens' codes for the whole K into shared memory once, then streams the
// weights of a contiguous range of row tiles through the cp.async ring without stopping at tile
// boundaries (the reduction and epilogue of one tile overlap the loads of the next). Against the
// kernel above this reads the activations from L2 once per CTA instead of once per row tile and
// keeps more weight bytes in flight across tiles. Same k-slot assignment, same epilogue, so the
// outputs are the same bits.
// DEEP doubles the ring (12 INT4 / 8 INT8 stages) for shapes whose codes leave the room: more
// weight bytes in flight per SM, the bound of a weight-streaming kernel at small M.
template <int MODE, int NT, int RT, bool DEEP>
struct RTr {
  using B = Tr<MODE, NT, RT>;
  static constexpr int KS = B::KS, BM = B::BM;
  static constexpr int RING = B::A_BYTES;                        // weight bytes per stage
  static constexpr int STAGES = (B::WBITS == 8 ? 4 : 6) * (DEEP ? 2 : 1);  // int8 rows are twice as long
  static constexpr int B_CHUNK = NT * 8 * B::BSTRIDE;            // one 128-channel chunk of tokens
  static constexpr int RED_BYTES = B::RED_BYTES;
  static int act_bytes(int K) { return ((K + BK - 1) / BK) * B_CHUNK; }
  static int smem(int K) { return STAGES * RING + RED_BYTES + act_bytes(K); }
};

template <int MODE, int NT, int RT, bool DEEP>
__global__ void __launch_bounds__(THREADS, 1) skinny_resident_kernel(GemmArgs g) {
  using C = Tr<MODE, NT, RT>;
  using R = RTr<MODE, NT, RT, DEEP>;
  constexpr int STAGES = R::STAGES;
  constexpr int KS = C::KS;
  extern __shared__ __align__(16) uint8_t smem[];
  const int tid = threadIdx.x;
  const int warp = tid >> 5, lane = tid & 31, gq = lane >> 2, tq = lane & 3;
  const int rt = warp % RT, ks = warp / RT;
  const int M = g.M, N = g.N, K = g.K;
  const int KC = (K + BK - 1) / BK;
  const int nst = (KC + KS - 1) / KS;                 // stages per row tile
  const int n_tiles = (N + C::BM - 1) / C::BM;
  const int t_begin = static_cast<int>((static_cast<long long>(blockIdx.x) * n_tiles) / gridDim.x);
  const int t_end = static_cast<int>((static_cast<long long>(blockIdx.x + 1) * n_tiles) / gridDim.x);
  const int total = (t_end - t_begin) * nst;          // (tile, stage) steps of this CTA
  const size_t wrow = static_cast<size_t>(K) * C::WBITS / 8;
  const uint8_t* W = reinterpret_cast<const uint8_t*>(g.w);
  const uint8_t* Bg = reinterpret_cast<const uint8_t*>(g.a);
  const uint32_t ring = smem_u32(smem);
  const uint32_t act = ring + STAGES * R::RING + R::RED_BYTES;
  int* red = reinterpret_cast<int*>(smem + STAGES * R::RING);

  auto load_w = [&](int slot, int step) {  // the weight slices of one (tile, stage) step
    const int tile = t_begin + step / nst, st = step % nst;
    load_weight_slices<C>(ring + slot * R::RING, W, wrow, tile * C::BM, st * KS, KC, N, K, tid);
  };

  pdl_trigger();
#pragma unroll
  for (int s = 0; s < STAGES - 1; ++s) {  // weights first: they do not depend on the prologue
    if (s < total) load_w(s, s);
    cp_async_commit();
  }
  pdl_wait();
  {  // every token code of the group, once: [chunk][token][BSTRIDE]
    const int pieces = KC * NT * 8 * C::BP;
    for (int i = tid; i < pieces; i += THREADS) {
      const int p = i % C::BP, r = (i / C::BP) % (NT * 8), chunk = i / (C::BP * NT * 8);
      const int kch = chunk * BK + p * 16;
      const bool ok = (r < M) && (kch < K);
      const uint8_t* src = ok ? Bg + static_cast<size_t>(r) * K + kch : Bg;
      cp_async16(act + chunk * R::B_CHUNK + r * C::BSTRIDE + p * 16, src, ok);
    }
    cp_async_commit();
  }
  cp_async_wait<0>();
  __syncthreads();

  const bool has_bias = g.bias != nullptr;
  const bool vec = (N % 8 == 0) && ((reinterpret_cast<uintptr_t>(g.out) & 15) == 0);
  constexpr int RG = C::BM / 8;
  constexpr int NTASK = NT * 8 * RG;
  int acc[NT][4];
#pragma unroll
  for (int b = 0; b < NT; ++b)
#pragma unroll
    for (int c = 0; c < 4; ++c) acc[b][c] = 0;

  for (int step = 0; step < total; ++step) {
    cp_async_wait<STAGES - 2>();
    __syncthreads();
    {
      const int nx = step + STAGES - 1;
      if (nx < total) load_w(nx % STAGES, nx);
      cp_async_commit();
    }
    const int st = step % nst;
    const int chunk = st * KS + ks;
    if (chunk < KC) {  // warp-uniform
      const uint32_t As = ring + (step % STAGES) * R::RING + ks * C::A_SLICE;
      mma_chunk_int<MODE, NT>(acc, As, act + chunk * R::B_CHUNK, rt * 16 + gq, gq, tq, C::ASTRIDE, C::BSTRIDE);
    }
    if (st == nst - 1) {  // this tile is complete: reduce the K slices, store, start the next tile
      const int n0 = (t_begin + step / nst) * C::BM;
      write_partials<C, NT>(red, acc, ks, rt, gq, tq);
#pragma unroll
      for (int j = 0; j < NT; ++j) acc[j][0] = acc[j][1] = acc[j][2] = acc[j][3] = 0;
      __syncthreads();
      for (int task = tid; task < NTASK; task += THREADS) {
        const int tok = task / RG, rg = task % RG;
        int sum[8];
        sum_partials<C, NT>(red, tok, rg, sum);
        store_tile_row8<MODE>(g, tok, n0 + rg * 8, sum, has_bias, vec);
      }
      // `red` is written again only at the end of the next tile, after the __syncthreads that
      // opens each of its steps: every thread has finished reading it by then
    }
  }
  cp_async_wait<0>();
}

template <int MODE, int NT, int RT, bool DEEP>
cudaError_t launch_resident_t(const GemmArgs& g, int ctas, cudaStream_t stream, bool pdl) {
  using R = RTr<MODE, NT, RT, DEEP>;
  auto kern = skinny_resident_kernel<MODE, NT, RT, DEEP>;
  const int smem = R::smem(g.K);
  if (smem > kResidentSmemMax) return cudaErrorInvalidValue;
  cudaError_t e = set_smem_once(reinterpret_cast<const void*>(kern), kResidentSmemMax);
  if (e != cudaSuccess) return e;
  const int n_tiles = (g.N + R::BM - 1) / R::BM;
  if (ctas <= 0) {
    int dev = 0, sms = 0, per_sm = 0;
    cudaGetDevice(&dev);
    cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, dev);
    if (cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kern, THREADS, smem) != cudaSuccess || per_sm < 1) {
      cudaGetLastError();
      per_sm = 1;
    }
    ctas = sms * per_sm;
  }
  ctas = ctas < n_tiles ? ctas : n_tiles;
  cudaLaunchAttribute attr[1];
  const cudaLaunchConfig_t cfg = launch_config(dim3(ctas, 1, 1), dim3(THREADS, 1, 1), smem, stream, pdl, attr);
  return cudaLaunchKernelEx(&cfg, kern, g);
}

template <int MODE, typename T16, int NT, int RT, bool LEAN = false>
cudaError_t launch_t(const GemmArgs& g, SkinnyCfg c, int* ws, int* ctr, cudaStream_t stream, bool pdl) {
  using C = Tr<MODE, NT, RT>;
  auto kern = skinny_kernel<MODE, T16, NT, RT, LEAN>;
  cudaError_t e = set_smem_once(reinterpret_cast<const void*>(kern), C::SMEM);
  if (e != cudaSuccess) return e;
  // Short K uses fewer ring slots than STAGES (slot s < stages of the CTA): allocate only those,
  // so more CTAs fit on an SM.
  const int kc = (g.K + BK - 1) / BK;
  const int nst_max = ((kc + c.split - 1) / c.split + C::KS - 1) / C::KS;
  const int slots = nst_max < C::STAGES ? nst_max : C::STAGES;
  const int smem = slots * C::STAGE_BYTES > C::RED_BYTES ? slots * C::STAGE_BYTES : C::RED_BYTES;
  cudaLaunchAttribute attr[1];
  const cudaLaunchConfig_t cfg = launch_config(dim3(c.split, (g.N + C::BM - 1) / C::BM, (g.M + NT * 8 - 1) / (NT * 8)),
                                               dim3(THREADS, 1, 1), smem, stream, pdl, attr);
  return cudaLaunchKernelEx(&cfg, kern, g, c.split, ws, ctr);
}

// Instantiated (nt, wr) pairs (compile time matters for the all-architecture CI build):
//   integer modes: (2,1) (2,2) (2,4) (4,1) (4,2) (4,4) (6,2) (6,4) (8,2) (8,4);
//   W4A16: (1,1) (1,2) (1,4) (2,1) (4,2) (8,4);
//   lean stage issue (c.lean, kind 9): the integer pairs, INT4 through the s8 MMA and INT8; W4A16
//   (1,1) (1,2) (1,4) (2,1) (the modulation GEMVs: M <= 16).
// nt = 6 (48-token groups) is for 33-48 tokens (GR00T's DiT runs 41): a quarter less MMA work and
// activation bytes per stage than nt = 8, so a third ring stage fits; explicit only (linear_cfg,
// the sweep) until a sweep shows where it wins.
// The lists are the single source of what exists: the launcher below and skinny_has_instance
// (the dispatch table's check) both read them. A key is nt * 10 + wr.
using IntKeys = std::integer_sequence<int, 21, 22, 24, 41, 42, 44, 62, 64, 82, 84>;
using W4A16Keys = std::integer_sequence<int, 11, 12, 14, 21, 42, 84>;
using W4A16LeanKeys = std::integer_sequence<int, 11, 12, 14, 21>;
template <int... KEYS>
constexpr bool has_key(std::integer_sequence<int, KEYS...>, int key) {
  return ((key == KEYS) || ...);
}

// The instance of (nt, wr) = (KEYS / 10, KEYS % 10) that `key` names, or cudaErrorInvalidValue.
template <int MODE, typename T16, bool LEAN, int... KEYS>
cudaError_t launch_key(std::integer_sequence<int, KEYS...>, int key, const GemmArgs& g, SkinnyCfg c, int* ws,
                       int* ctr, cudaStream_t st, bool pdl) {
  cudaError_t r = cudaErrorInvalidValue;
  (void)((key == KEYS ? (r = launch_t<MODE, T16, KEYS / 10, KEYS % 10, LEAN>(g, c, ws, ctr, st, pdl), true) : false) ||
         ...);
  return r;
}

template <int MODE, typename T16>
cudaError_t launch_mode(const GemmArgs& g, SkinnyCfg c, int* ws, int* ctr, cudaStream_t st, bool pdl) {
  if (c.split < 1 || g.K % 32 != 0) return cudaErrorInvalidValue;
  if (c.split > 1 && (ws == nullptr || ctr == nullptr)) return cudaErrorInvalidValue;
  if (c.split > (g.K + BK - 1) / BK) return cudaErrorInvalidValue;
  const int key = c.nt * 10 + c.wr;
  if constexpr (MODE == W4A16) {
    return c.lean ? launch_key<MODE, T16, true>(W4A16LeanKeys{}, key, g, c, ws, ctr, st, pdl)
                  : launch_key<MODE, T16, false>(W4A16Keys{}, key, g, c, ws, ctr, st, pdl);
  } else if (c.lean) {
    if constexpr (MODE == W4A4_S8 || MODE == W8A8)
      return launch_key<MODE, T16, true>(IntKeys{}, key, g, c, ws, ctr, st, pdl);
    return cudaErrorInvalidValue;
  } else {
    return launch_key<MODE, T16, false>(IntKeys{}, key, g, c, ws, ctr, st, pdl);
  }
}

template <int MODE, bool DEEP>
cudaError_t launch_resident_ring(const GemmArgs& g, SkinnyCfg c, cudaStream_t st, bool pdl) {
  switch (c.nt * 10 + c.wr) {
    case 22: return launch_resident_t<MODE, 2, 2, DEEP>(g, c.split, st, pdl);
    case 42: return launch_resident_t<MODE, 4, 2, DEEP>(g, c.split, st, pdl);
    case 82: return launch_resident_t<MODE, 8, 2, DEEP>(g, c.split, st, pdl);
    case 84: return launch_resident_t<MODE, 8, 4, DEEP>(g, c.split, st, pdl);
    default: return cudaErrorInvalidValue;
  }
}

// c.stages: 0 the default ring, 1 the deep one (DEEP above).
template <int MODE>
cudaError_t launch_resident_mode(const GemmArgs& g, SkinnyCfg c, cudaStream_t st, bool pdl) {
  if (g.K % 32 != 0 || g.M > c.nt * 8) return cudaErrorInvalidValue;
  if (c.stages == 0) return launch_resident_ring<MODE, false>(g, c, st, pdl);
  if (c.stages == 1) return launch_resident_ring<MODE, true>(g, c, st, pdl);
  return cudaErrorInvalidValue;
}

}  // namespace

bool skinny_has_instance(int wbits, int nt, int wr, bool lean) {
  const int key = nt * 10 + wr;
  if (nt < 1 || nt > 9 || wr < 1 || wr > 9) return false;
  if (wbits == 16) return lean ? has_key(W4A16LeanKeys{}, key) : has_key(W4A16Keys{}, key);
  return (wbits == 4 || wbits == 8) && has_key(IntKeys{}, key);
}

size_t skinny_workspace_words(int M, int N, SkinnyCfg c) {
  if (c.split <= 1) return 0;
  const int bm = 16 * c.wr;
  const size_t tiles = static_cast<size_t>((N + bm - 1) / bm) * ((M + c.nt * 8 - 1) / (c.nt * 8));
  return tiles * c.split * static_cast<size_t>(c.nt * 8) * bm;
}
size_t skinny_tiles(int M, int N, SkinnyCfg c) {
  const int bm = 16 * c.wr;
  return static_cast<size_t>((N + bm - 1) / bm) * ((M + c.nt * 8 - 1) / (c.nt * 8));
}

cudaError_t launch_skinny(const GemmArgs& g, int wbits, bool s4, SkinnyCfg cfg, int* ws, int* ctr,
                          cudaStream_t stream, bool pdl) {
  if (g.M == 0 || g.N == 0) return cudaSuccess;
  if (wbits == 8) return launch_mode<W8A8, __nv_bfloat16>(g, cfg, ws, ctr, stream, pdl);
  if (wbits == 4) return s4 ? launch_mode<W4A4_S4, __nv_bfloat16>(g, cfg, ws, ctr, stream, pdl)
                            : launch_mode<W4A4_S8, __nv_bfloat16>(g, cfg, ws, ctr, stream, pdl);
  return cudaErrorInvalidValue;
}

template <int MODE, bool DEEP>
int resident_smem_ring(int K, SkinnyCfg c) {
  switch (c.nt * 10 + c.wr) {
    case 22: return RTr<MODE, 2, 2, DEEP>::smem(K);
    case 42: return RTr<MODE, 4, 2, DEEP>::smem(K);
    case 82: return RTr<MODE, 8, 2, DEEP>::smem(K);
    case 84: return RTr<MODE, 8, 4, DEEP>::smem(K);
    default: return -1;
  }
}

template <int MODE>
int resident_smem(int K, SkinnyCfg c) {
  if (c.stages == 0) return resident_smem_ring<MODE, false>(K, c);
  if (c.stages == 1) return resident_smem_ring<MODE, true>(K, c);
  return -1;
}

bool skinny_resident_has_instance(int nt, int wr) {
  SkinnyCfg c{};
  c.nt = nt;
  c.wr = wr;
  return resident_smem_ring<W8A8, false>(BK, c) > 0;  // the launcher's own switch
}

bool skinny_resident_fits(int M, int K, int wbits, SkinnyCfg c) {
  if (M > c.nt * 8 || K % 32 != 0) return false;
  const int need = wbits == 8 ? resident_smem<W8A8>(K, c) : resident_smem<W4A4_S8>(K, c);
  return need > 0 && need <= kResidentSmemMax;
}

cudaError_t launch_skinny_resident(const GemmArgs& g, int wbits, bool s4, SkinnyCfg cfg, cudaStream_t stream, bool pdl) {
  if (g.M == 0 || g.N == 0) return cudaSuccess;
  if (wbits == 8) return launch_resident_mode<W8A8>(g, cfg, stream, pdl);
  if (wbits == 4) return s4 ? launch_resident_mode<W4A4_S4>(g, cfg, stream, pdl)
                            : launch_resident_mode<W4A4_S8>(g, cfg, stream, pdl);
  return cudaErrorInvalidValue;
}

cudaError_t launch_w4a16(const W4A16Args& a, SkinnyCfg cfg, int* ws, int* ctr, cudaStream_t stream, bool pdl) {
  if (a.M == 0 || a.N == 0) return cudaSuccess;
  GemmArgs g = {};
  g.a = reinterpret_cast<const int8_t*>(a.x);
  g.delta = nullptr;
  g.w = a.w;
  g.w_scale = a.w_scale;
  g.bias = a.bias;
  g.out = a.out;
  g.out_dtype = (a.x_dtype == IN_F16) ? OUT_F16 : OUT_BF16;
  g.M = a.M; g.N = a.N; g.K = a.K;
  if (a.x_dtype == IN_BF16) return launch_mode<W4A16, __nv_bfloat16>(g, cfg, ws, ctr, stream, pdl);
  if (a.x_dtype == IN_F16) return launch_mode<W4A16, __half>(g, cfg, ws, ctr, stream, pdl);
  return cudaErrorInvalidValue;
}

}  // namespace fqk
