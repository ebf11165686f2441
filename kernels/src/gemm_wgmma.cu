// Medium-M W4A4 / W8A8 GEMM for sm_90a (Hopper): warpgroup MMA (wgmma) with both operands in
// shared memory, int32 accumulation, epilogue y = s_j * delta_t * acc + b_j (eq. integer).
//
// Orientation: tokens are wgmma's M side (64 per consumer warpgroup), weight rows its N side.
// Activation codes [M, K] and int8 weights [N, K] are both K-major, so they are copied as they
// are (TMA, into the 128-byte-swizzled layout the descriptors read). INT4 weights are staged
// packed and unpacked once per stage into a ring of int8 tiles (each code as 16 * code; the
// int32 sum is shifted right by 4 at the end, exactly).
//
// Warp specialization: thread 0 of warpgroup 0 issues the copies, two TMA bulk tensor copies
// per stage (activation tile and weight tile, 128-byte swizzle done by the copy engine, rows past
// M / N and channels past K zero-filled) completing on the stage's `full` mbarrier. For INT4
// weights, warps 1..3 of warpgroup 0 (the unpackers) turn the packed stage into an int8 tile of
// the unpacked ring, fence it for the async proxy and signal `ufull`; warpgroups 1..C only run
// wgmma, so unpacking overlaps the tensor cores instead of stalling them.
// A stage slot is released on its `empty` mbarrier once the consumers' wgmmas that read its
// activation tile have retired (wgmma.wait_group 1 after the next stage's wgmmas are issued)
// and, for INT4, once the unpackers have read its packed weights; an unpacked tile is released
// on `uempty` by the consumers at the same point.
//
// CTA tile: 64 * WGM tokens x BN * WGN weight rows, consumer c = (c % WGM, c / WGM).
//
// Optional 2-CTA cluster along M (CM = 2): the two CTAs of a cluster compute neighbouring token
// tiles against the same weight tile. Each loads its own activation tile and one half of the
// weight tile, multicast into both CTAs' shared memory, so the weight bytes read from L2 per CTA
// are halved (at M >= 256 the kernel is limited by L2 -> SM bandwidth, not by the tensor cores).
// A stage slot is then written by both producers, so it is released on the `empty` barriers of
// both CTAs (remote mbarrier arrive), and neither CTA exits before the other is done with it.
#include <cuda.h>
#include <cudaTypedefs.h>

#include <type_traits>
#include <utility>

#include "api.h"
#include "common.cuh"
#include "prologue_math.cuh"
#include "wgmma_s8.cuh"

// The helpers below are only referenced by the sm_90a kernel body.
#pragma nv_diag_suppress 177

namespace fqk {
namespace {

FQ_DEV void wgmma_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
FQ_DEV void wgmma_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
template <int N>
FQ_DEV void wgmma_wait() {
  asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(N) : "memory");
}
FQ_DEV void fence_proxy_async() { asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory"); }
template <int R>
FQ_DEV void fence_operand(int (&d)[R]) {
#pragma unroll
  for (int i = 0; i < R; ++i) asm volatile("" : "+r"(d[i])::"memory");
}
FQ_DEV void mbar_init(uint32_t bar, int count) {
  asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;\n" ::"r"(bar), "r"(count) : "memory");
}
FQ_DEV void mbar_arrive(uint32_t bar) {
  asm volatile("mbarrier.arrive.shared::cta.b64 _, [%0];\n" ::"r"(bar) : "memory");
}
FQ_DEV uint32_t cluster_rank() {
  uint32_t r;
  asm volatile("mov.u32 %0, %%cluster_ctarank;\n" : "=r"(r));
  return r;
}
// Arrive on the barrier at the same shared-memory offset in CTA `rank` of the cluster.
FQ_DEV void mbar_arrive_cluster(uint32_t bar, uint32_t rank) {
  uint32_t remote;
  asm volatile("mapa.shared::cluster.u32 %0, %1, %2;\n" : "=r"(remote) : "r"(bar), "r"(rank));
  asm volatile("mbarrier.arrive.release.cluster.shared::cluster.b64 _, [%0];\n" ::"r"(remote) : "memory");
}
FQ_DEV void cluster_sync() {
  asm volatile("barrier.cluster.arrive.release.aligned;\nbarrier.cluster.wait.acquire.aligned;\n" ::: "memory");
}
FQ_DEV void fence_mbar_init() { asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory"); }
FQ_DEV void mbar_arrive_expect_tx(uint32_t bar, uint32_t bytes) {
  asm volatile("mbarrier.arrive.expect_tx.shared::cta.b64 _, [%0], %1;\n" ::"r"(bar), "r"(bytes) : "memory");
}
FQ_DEV void tma_load_2d(uint32_t dst, const CUtensorMap* map, int c0, int c1, uint32_t bar) {
  asm volatile(
      "cp.async.bulk.tensor.2d.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1, {%2, %3}], [%4];\n" ::"r"(dst),
      "l"(reinterpret_cast<uint64_t>(map)), "r"(c0), "r"(c1), "r"(bar)
      : "memory");
}
// The same box into the same shared-memory offset of every CTA in `mask`, each CTA's barrier
// at `bar` receiving the bytes that land in it.
FQ_DEV void tma_load_2d_mc(uint32_t dst, const CUtensorMap* map, int c0, int c1, uint32_t bar, uint16_t mask) {
  asm volatile(
      "cp.async.bulk.tensor.2d.shared::cluster.global.mbarrier::complete_tx::bytes.multicast::cluster"
      " [%0], [%1, {%2, %3}], [%4], %5;\n" ::"r"(dst),
      "l"(reinterpret_cast<uint64_t>(map)), "r"(c0), "r"(c1), "r"(bar), "h"(mask)
      : "memory");
}
FQ_DEV void tma_prefetch_desc(const CUtensorMap* map) {
  asm volatile("prefetch.tensormap [%0];\n" ::"l"(reinterpret_cast<uint64_t>(map)) : "memory");
}
FQ_DEV void mbar_wait(uint32_t bar, uint32_t parity) {
  asm volatile(
      "{\n.reg .pred P1;\nWAIT_%=:\n"
      "mbarrier.try_wait.parity.shared::cta.b64 P1, [%0], %1;\n"
      "@!P1 bra WAIT_%=;\n}\n" ::"r"(bar),
      "r"(parity)
      : "memory");
}
FQ_DEV void named_bar_sync(int id, int nthreads) {
  asm volatile("bar.sync %0, %1;\n" ::"r"(id), "r"(nthreads) : "memory");
}
template <int R>
FQ_DEV void setmaxnreg_inc() {
  asm volatile("setmaxnreg.inc.sync.aligned.u32 %0;\n" ::"n"(R));
}
template <int R>
FQ_DEV void setmaxnreg_dec() {
  asm volatile("setmaxnreg.dec.sync.aligned.u32 %0;\n" ::"n"(R));
}

// Cross-CTA hand-off of the fused prologue (FusedPrologue, api.h): a counter polled with relaxed
// GPU-scope loads and a short sleep between them, then one acquire fence (an acquire load in the
// loop would also invalidate the SM's L1 at every poll, under the quantizing warps' loads of x);
// a trap after about 2^24 polls (seconds) instead of a hang should a count never arrive. And the
// proxy fence between the quantizing CTAs' generic stores of the codes and the other CTAs' TMA
// (async proxy) reads of them.
FQ_DEV int ld_relaxed_gpu(const int* p) {
  int v;
  asm volatile("ld.relaxed.gpu.global.b32 %0, [%1];\n" : "=r"(v) : "l"(p) : "memory");
  return v;
}
FQ_DEV void wait_count(const int* p, int target) {
  for (uint32_t n = 0; ld_relaxed_gpu(p) < target;) {
    __nanosleep(32);
    if (++n == (1u << 24)) __trap();
  }
  asm volatile("fence.acq_rel.gpu;\n" ::: "memory");
}
FQ_DEV void fence_proxy_async_global() { asm volatile("fence.proxy.async.global;\n" ::: "memory"); }

// K-major operand tile of 128-byte rows, 128-byte swizzle, 8-row groups 1024 bytes apart.
FQ_DEV uint64_t desc_sw128(uint32_t saddr) {
  uint64_t d = 0;
  d |= static_cast<uint64_t>((saddr & 0x3FFFF) >> 4);
  d |= static_cast<uint64_t>(1) << 16;           // leading byte offset (unused for swizzled K-major)
  d |= static_cast<uint64_t>(1024 >> 4) << 32;   // stride byte offset: next 8-row group
  d |= static_cast<uint64_t>(1) << 62;           // SWIZZLE_128B
  return d;
}
FQ_DEV uint32_t swz(int r, int c) { return static_cast<uint32_t>(r * 128 + ((c ^ (r & 7)) << 4)); }

// Packed INT4 weight rows (64 bytes per 128 channels) -> the int8 tile wgmma reads (16 * code per
// byte, 128-byte swizzle); 16-byte pieces first, first + step, ... shared by the calling threads.
FQ_DEV void unpack_int4_tile(uint32_t src0, uint32_t dst0, int first, int rows, int step) {
#pragma unroll 2
  for (int i = first; i < rows * 4; i += step) {
    const int r = i >> 2, q = i & 3;
    const uint4 v = lds128(src0 + r * 64 + q * 16);
    uint32_t o[8];
    unpack8_x16(v.x, o[0], o[1]);
    unpack8_x16(v.y, o[2], o[3]);
    unpack8_x16(v.z, o[4], o[5]);
    unpack8_x16(v.w, o[6], o[7]);
    sts128(dst0 + swz(r, 2 * q), o[0], o[1], o[2], o[3]);
    sts128(dst0 + swz(r, 2 * q + 1), o[4], o[5], o[6], o[7]);
  }
}

// Split-K fix-up of both wgmma kernels, called by every consumer thread (ct = its index among
// the CTH consumers) once its accumulators are final: each CTA of a tile stores its ACC
// accumulators to the workspace in register order (16-byte pieces, consecutive consumer threads
// adjacent) and takes a ticket; the last CTA of the tile adds the others' partials to its own
// registers (integer sums: exact in any order) and resets the ticket for the next launch.
// Returns whether this CTA is that last one, the one that runs the epilogue.
template <int ACC, int CTH>
FQ_DEV bool split_k_reduce(int (&acc)[ACC], int* ws, int* ctr, int split, int rank, int ct, int& s_last) {
  constexpr int R4 = ACC / 4;  // int4 pieces per thread
  const size_t tile = static_cast<size_t>(blockIdx.y) * gridDim.x + blockIdx.x;
  int4* wt = reinterpret_cast<int4*>(ws) + tile * split * (R4 * CTH);
  int4* mine = wt + static_cast<size_t>(rank) * (R4 * CTH);
#pragma unroll
  for (int r = 0; r < R4; ++r) mine[r * CTH + ct] = make_int4(acc[4 * r], acc[4 * r + 1], acc[4 * r + 2], acc[4 * r + 3]);
  __threadfence();
  named_bar_sync(2, CTH);
  if (ct == 0) s_last = (atomicAdd(ctr + tile, 1) == split - 1) ? 1 : 0;
  named_bar_sync(2, CTH);
  if (!s_last) return false;
  __threadfence();
  for (int q = 0; q < split; ++q) {
    if (q == rank) continue;
    const int4* src = wt + static_cast<size_t>(q) * (R4 * CTH);
#pragma unroll
    for (int r = 0; r < R4; ++r) {
      const int4 v = __ldcg(src + r * CTH + ct);
      acc[4 * r] += v.x;
      acc[4 * r + 1] += v.y;
      acc[4 * r + 2] += v.z;
      acc[4 * r + 3] += v.w;
    }
  }
  if (ct == 0) ctr[tile] = 0;
  return true;
}

// Second half of both kernels' staged epilogue: one warpgroup's float32 outputs, staged in shared
// memory at stg as [token][LD] (ROWS tokens, 4 * TPR weight rows from nb), to out[m_first + t, nb..]
// for the tokens below M. TPR threads a token row, four consecutive outputs each: one 8-byte
// (16-bit types) or 16-byte (float32) store where N and the pointer allow, else one per output.
template <int TPR, int ROWS, int LD>
FQ_DEV void store_staged(const GemmArgs& g, uint32_t stg, int ct, int m_first, int nb) {
  const int q = ct % TPR;
  const int nq = nb + 4 * q;
  const bool vec = (g.N % 4 == 0) && (reinterpret_cast<uintptr_t>(g.out) % 16 == 0) && nq + 4 <= g.N;
  for (int t = ct / TPR; t < ROWS && m_first + t < g.M; t += 128 / TPR) {
    const uint4 v = lds128(stg + static_cast<uint32_t>(t * LD + 4 * q) * 4u);
    const float y[4] = {__uint_as_float(v.x), __uint_as_float(v.y), __uint_as_float(v.z), __uint_as_float(v.w)};
    const size_t o = static_cast<size_t>(m_first + t) * g.N + nq;
    if (vec) {
      store4(g.out, g.out_dtype, o, y[0], y[1], y[2], y[3]);
    } else {
#pragma unroll
      for (int i = 0; i < 4; ++i)
        if (nq + i < g.N) store1(g.out, g.out_dtype, o + i, y[i]);
    }
  }
}

template <int WBITS, int WGM, int WGN, int BN, int CM, int U>
struct WTr {
  static_assert(CM == 1 || CM == 2, "cluster size along M");
  static constexpr int NC = WGM * WGN;                // consumer warpgroups
  static constexpr int NTH = 128 * (NC + 1);
  static constexpr int CTH = 128 * NC;                // consumer threads
  static constexpr int BMT = 64 * WGM;                // tokens per CTA
  static constexpr int BNT = BN * WGN;                // weight rows per CTA
  static constexpr int A_BYTES = BMT * 128;
  static constexpr int W_BYTES = (WBITS == 4) ? BNT * 64 : BNT * 128;
  static constexpr int W_PART = W_BYTES / CM;         // weight bytes this CTA's producer loads
  static constexpr int W_ROWS_PART = BNT / CM;
  static constexpr int STAGE = A_BYTES + W_BYTES;
  static constexpr int WUN_BYTES = (WBITS == 4) ? BNT * 128 : 0;
  static constexpr int UST = (WBITS == 4) ? 2 : 0;    // unpacked int8 weight tiles in the ring
  // U = 1: warps 1..3 of warpgroup 0 unpack INT4 (version 4); U = 0: the consumers do (version 3)
  static constexpr bool PU = (WBITS == 4) && U == 1;
  static constexpr int UNPACKERS = PU ? 96 : 0;
  static constexpr int BUDGET = 200 * 1024;
  static constexpr int S0 = (BUDGET - UST * WUN_BYTES) / STAGE;
  static constexpr int STAGES = S0 > 6 ? 6 : (S0 < 2 ? 2 : S0);
  // full[STAGES], empty[STAGES], ufull[UST], uempty[UST]
  static constexpr int BAR_BYTES = (2 * STAGES + 2 * UST) * 8;
  static constexpr int SMEM = STAGES * STAGE + UST * WUN_BYTES + 1024 + BAR_BYTES;  // + alignment slack
  // Epilogue staging in the drained rings: float32 [token][weight row] per consumer warpgroup,
  // BN + 8 floats a token (a quad's pairs of a warp's 8-byte stores land in different banks).
  static constexpr int EPI_LD = BN + 8;
  static constexpr int EPI_BYTES = 64 * EPI_LD * 4;
  static_assert(NC * EPI_BYTES <= STAGES * STAGE + UST * WUN_BYTES, "the epilogue tile fits the rings");
};

template <int WBITS, int WGM, int WGN, int BN, int CM, int U>
__global__ void __launch_bounds__(128 * (WGM * WGN + 1), 1)
    wgmma_kernel(GemmArgs g, const __grid_constant__ CUtensorMap tmA, const __grid_constant__ CUtensorMap tmW,
                 int split, int* __restrict__ ws, int* __restrict__ ctr) {
#if defined(__CUDA_ARCH__) && defined(__CUDA_ARCH_FEAT_SM90_ALL)
  using C = WTr<WBITS, WGM, WGN, BN, CM, U>;
  constexpr int STAGES = C::STAGES;
  extern __shared__ uint8_t smem_raw[];
  __shared__ int s_last;
  const uint32_t base = (smem_u32(smem_raw) + 1023u) & ~1023u;
  const uint32_t wun_base = base + STAGES * C::STAGE;
  // full[s] at +8s, empty[s] at +8(STAGES+s), ufull[u] at +8(2 STAGES+u), uempty[u] after those
  const uint32_t bar_base = wun_base + C::UST * C::WUN_BYTES;
  const uint32_t ufull_base = bar_base + 8 * 2 * STAGES;
  const uint32_t uempty_base = ufull_base + 8 * C::UST;

  const int tid = threadIdx.x;
  const int wg = tid >> 7;
  const int M = g.M, N = g.N, K = g.K;
  const int m0 = blockIdx.x * C::BMT;
  const int n0 = blockIdx.y * C::BNT;
  // Split-K (split > 1, no cluster): CTA z of a tile takes 128-channel chunks [c0, c0 + KC) of
  // the K_all chunks; every loop below runs over its KC chunks, the copies offset by c0.
  const int K_all = (K + 127) / 128;
  const int rank = blockIdx.z;
  const int c0 = (rank * K_all) / split;
  const int KC = ((rank + 1) * K_all) / split - c0;

  if (tid == 0) {
    for (int s = 0; s < STAGES; ++s) {
      mbar_init(bar_base + 8 * s, 1);  // one arrive.expect_tx per fill
      // one arrival per consumer warp and per unpacker warp (INT4), from every CTA of the cluster
      mbar_init(bar_base + 8 * (STAGES + s), (4 * C::NC + C::UNPACKERS / 32) * CM);
    }
    for (int u = 0; C::PU && u < C::UST; ++u) {
      mbar_init(ufull_base + 8 * u, C::UNPACKERS);  // every unpacker thread, after its proxy fence
      mbar_init(uempty_base + 8 * u, 4 * C::NC);    // one arrival per consumer warp
    }
    if constexpr (CM > 1) fence_mbar_init();
  }
  const uint32_t crank = (CM > 1) ? cluster_rank() : 0u;
  // Release a stage slot: on this CTA's barrier, and with a cluster on the peer's too (its
  // producer multicasts into this CTA's slot).
  auto release_slot = [&](uint32_t bar) {
    if constexpr (CM > 1) {
#pragma unroll
      for (int r = 0; r < CM; ++r) mbar_arrive_cluster(bar, static_cast<uint32_t>(r));
    } else {
      mbar_arrive(bar);
    }
  };
  if constexpr (CM > 1) cluster_sync();  // the peer's barriers are initialised before any multicast
  else __syncthreads();
  pdl_trigger();

  if (wg == 0) {
    // ------------------------------- producer ----------------------------------------------------
    // Version 4's unpacker warps do real work: they keep the launch's register budget (168, which
    // the consumers also fit in without spills).
    if constexpr (C::NC == 2 && !C::PU) setmaxnreg_dec<40>();
    if (tid == 0) {
      tma_prefetch_desc(&tmA);
      tma_prefetch_desc(&tmW);
      constexpr int WCH = (WBITS == 4) ? 64 : 128;  // weight bytes per row and chunk
      const int n_first = KC < STAGES ? KC : STAGES;
      auto load_w = [&](int slot, int s) {
        const uint32_t dst = base + slot * C::STAGE + C::A_BYTES + crank * C::W_PART;
        const int row = n0 + static_cast<int>(crank) * C::W_ROWS_PART;
        if constexpr (CM > 1) tma_load_2d_mc(dst, &tmW, (c0 + s) * WCH, row, bar_base + 8 * slot, (1u << CM) - 1);
        else tma_load_2d(dst, &tmW, (c0 + s) * WCH, row, bar_base + 8 * slot);
      };
      for (int s = 0; s < n_first; ++s) {  // weights do not depend on the previous kernel
        mbar_arrive_expect_tx(bar_base + 8 * s, C::STAGE);  // own activations + every weight part
        load_w(s, s);
      }
      pdl_wait();
      for (int s = 0; s < n_first; ++s) tma_load_2d(base + s * C::STAGE, &tmA, (c0 + s) * 128, m0, bar_base + 8 * s);
      for (int s = STAGES; s < KC; ++s) {
        const int slot = s % STAGES;
        mbar_wait(bar_base + 8 * (STAGES + slot), static_cast<uint32_t>((s / STAGES - 1) & 1));
        mbar_arrive_expect_tx(bar_base + 8 * slot, C::STAGE);
        load_w(slot, s);
        tma_load_2d(base + slot * C::STAGE, &tmA, (c0 + s) * 128, m0, bar_base + 8 * slot);
      }
    } else if constexpr (C::PU) {  // instances without unpackers have no ring to index here
      // ---------------------------- unpackers (warps 1..3) -------------------------------------
      // (lanes 1..31 of warp 0 stay idle: taking them in made `ut` negative, so the unpack
      // indexed shared memory below the tile: the launch failure of 2026-12-14)
      const int ut = tid - 32;  // 0 .. 95
      for (int s = 0; tid >= 32 && s < KC; ++s) {
        const int slot = s % STAGES, u = s % C::UST;
        mbar_wait(bar_base + 8 * slot, static_cast<uint32_t>((s / STAGES) & 1));
        if (s >= C::UST) mbar_wait(uempty_base + 8 * u, static_cast<uint32_t>((s / C::UST - 1) & 1));
        const uint32_t src0 = base + slot * C::STAGE + C::A_BYTES;
        const uint32_t dst0 = wun_base + u * C::WUN_BYTES;
        unpack_int4_tile(src0, dst0, ut, C::BNT, C::UNPACKERS);
        fence_proxy_async();  // generic stores -> read by wgmma (async proxy)
        mbar_arrive(ufull_base + 8 * u);
        __syncwarp();  // every lane's packed loads have returned: the slot may refill
        if ((tid & 31) == 0) release_slot(bar_base + 8 * (STAGES + slot));
      }
    }
  } else {
    // ------------------------------- consumers ---------------------------------------------------
    if constexpr (C::NC == 2 && !C::PU) setmaxnreg_inc<232>();
    const int c = wg - 1;
    const int cm = c % WGM, cn = c / WGM;
    const int lane = tid & 31, warp_in_wg = (tid >> 5) & 3;
    // Not initialised: the first wgmma runs with scale-d = 0 (d = A B). Any other write to the
    // accumulators inside the async window would make ptxas serialize the wgmmas (C7515).
    int acc[BN / 2];
    for (int s = 0; s < KC; ++s) {
      const int slot = s % STAGES;
      mbar_wait(bar_base + 8 * slot, static_cast<uint32_t>((s / STAGES) & 1));
      uint32_t wtile;
      if constexpr (C::PU) {
        const int u = s % C::UST;
        mbar_wait(ufull_base + 8 * u, static_cast<uint32_t>((s / C::UST) & 1));
        wtile = wun_base + u * C::WUN_BYTES + cn * BN * 128;
      } else if constexpr (WBITS == 4) {
        // version 3: every consumer has retired the wgmmas of stage s-2, which read Wun[s & 1]
        named_bar_sync(1, C::CTH);
        const int ct = tid - 128;
        const uint32_t src0 = base + slot * C::STAGE + C::A_BYTES;
        const uint32_t dst0 = wun_base + (s & 1) * C::WUN_BYTES;
        unpack_int4_tile(src0, dst0, ct, C::BNT, C::CTH);
        fence_proxy_async();  // generic stores -> read by wgmma (async proxy)
        named_bar_sync(1, C::CTH);
        wtile = dst0 + cn * BN * 128;
      } else {
        wtile = base + slot * C::STAGE + C::A_BYTES + cn * BN * 128;
      }
      const uint64_t da = desc_sw128(base + slot * C::STAGE + cm * 64 * 128);
      const uint64_t db = desc_sw128(wtile);
      wgmma_fence();
#pragma unroll
      for (int kk = 0; kk < 4; ++kk)  // +32 bytes per k32 step inside the swizzled 128-byte rows
        WgmmaS8<BN>::mma(acc, da + 2 * kk, db + 2 * kk, (s > 0 || kk > 0) ? 1 : 0);
      wgmma_commit();
      wgmma_wait<1>();  // the wgmmas of stage s-1 have retired: release its slot
      if (s > 0 && lane == 0) {
        release_slot(bar_base + 8 * (STAGES + (s - 1) % STAGES));
        if constexpr (C::PU) mbar_arrive(uempty_base + 8 * ((s - 1) % C::UST));
      }
    }
    wgmma_wait<0>();
    fence_operand(acc);
    // split-K: the last CTA of the tile holds the whole sums and runs the epilogue
    if (split > 1 && !split_k_reduce<BN / 2, C::CTH>(acc, ws, ctr, split, rank, tid - 128, s_last)) return;
    pdl_wait();  // delta comes from the preceding kernel (already complete: the producer waited)

    // ---- epilogue: acc[4j + e] = (token g, row 8j + 2t + e), acc[4j + 2 + e] = (token g + 8, same).
    // Through shared memory, so that the stores to `out` [M, N] are whole 16-byte pieces of token
    // rows (written directly, a warp's store held 4-byte pairs of eight token rows). Every
    // consumer's wgmmas have retired once all pass barrier 3 (and every copy and unpack they
    // waited for has landed), so the rings are free; consumer c stages its 64 tokens x BN rows at
    // c * EPI_BYTES, each value epi_int of its sum as before (the same float32, rounded to the
    // output type by the same conversion).
    named_bar_sync(3, C::CTH);
    const int g8 = lane >> 2, t4 = lane & 3;
    const uint32_t stg = base + c * C::EPI_BYTES;
    const int tr = warp_in_wg * 16 + g8;  // this thread's tokens tr, tr + 8 of the warpgroup's 64
    const int mr = m0 + cm * 64 + tr;
    const float d0 = mr < M ? g.delta[mr] : 0.f;  // tokens past M are never stored
    const float d1 = mr + 8 < M ? g.delta[mr + 8] : 0.f;
    const bool has_bias = g.bias != nullptr;
    constexpr int SH = (WBITS == 4) ? 4 : 0;
    const int nb = n0 + cn * BN;
#pragma unroll
    for (int j = 0; j < BN / 8; ++j) {
      const int n = nb + 8 * j + 2 * t4;
      const bool n0ok = n < N, n1ok = n + 1 < N;
      const float s0 = n0ok ? g.w_scale[n] : 0.f, s1 = n1ok ? g.w_scale[n + 1] : 0.f;
      const float b0 = (has_bias && n0ok) ? g.bias[n] : 0.f, b1 = (has_bias && n1ok) ? g.bias[n + 1] : 0.f;
      const uint32_t at = stg + static_cast<uint32_t>(tr * C::EPI_LD + 8 * j + 2 * t4) * 4u;
      sts64(at, epi_int(acc[4 * j] >> SH, d0, s0, b0, has_bias), epi_int(acc[4 * j + 1] >> SH, d0, s1, b1, has_bias));
      sts64(at + 8u * C::EPI_LD * 4u, epi_int(acc[4 * j + 2] >> SH, d1, s0, b0, has_bias),
            epi_int(acc[4 * j + 3] >> SH, d1, s1, b1, has_bias));
    }
    named_bar_sync(4 + c, 128);  // this warpgroup's tile is staged
    store_staged<BN / 4, 64, C::EPI_LD>(g, stg, tid & 127, m0 + cm * 64, nb);  // BN / 4 threads a token row
  }
  if constexpr (CM > 1) {
    // Neither CTA leaves while the peer may still multicast into it or arrive on its barriers.
    asm volatile("barrier.cluster.arrive.release;\nbarrier.cluster.wait.acquire;\n" ::: "memory");
  }
#else
  (void)g;
  (void)tmA;
  (void)tmW;
  (void)split;
  (void)ws;
  (void)ctr;
  __trap();
#endif
}

PFN_cuTensorMapEncodeTiled_v12000 encode_fn() {
  static PFN_cuTensorMapEncodeTiled_v12000 fn = [] {
    void* p = nullptr;
    cudaDriverEntryPointQueryResult q;
    if (cudaGetDriverEntryPointByVersion("cuTensorMapEncodeTiled", &p, 12000, cudaEnableDefault, &q) != cudaSuccess ||
        q != cudaDriverEntryPointSuccess) {
      cudaGetLastError();
      p = nullptr;
    }
    return reinterpret_cast<PFN_cuTensorMapEncodeTiled_v12000>(p);
  }();
  return fn;
}

// 2-D map of a row-major uint8 matrix [rows, row_bytes] with boxes of box_rows x box_bytes.
bool make_map(CUtensorMap* map, const void* ptr, uint64_t row_bytes, uint64_t rows, uint32_t box_bytes,
              uint32_t box_rows, bool swizzle128) {
  auto fn = encode_fn();
  if (fn == nullptr) return false;
  cuuint64_t dims[2] = {row_bytes, rows};
  cuuint64_t strides[1] = {row_bytes};
  cuuint32_t box[2] = {box_bytes, box_rows};
  cuuint32_t estr[2] = {1, 1};
  return fn(map, CU_TENSOR_MAP_DATA_TYPE_UINT8, 2, const_cast<void*>(ptr), dims, strides, box, estr,
            CU_TENSOR_MAP_INTERLEAVE_NONE, swizzle128 ? CU_TENSOR_MAP_SWIZZLE_128B : CU_TENSOR_MAP_SWIZZLE_NONE,
            CU_TENSOR_MAP_L2_PROMOTION_L2_256B, CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE) == CUDA_SUCCESS;
}

template <int WBITS, int WGM, int WGN, int BN, int CM, int U>
cudaError_t launch_t(const GemmArgs& g, int split, int* ws, int* ctr, cudaStream_t stream, bool pdl) {
  using C = WTr<WBITS, WGM, WGN, BN, CM, U>;
  auto kern = wgmma_kernel<WBITS, WGM, WGN, BN, CM, U>;
  cudaError_t e = set_smem_once(reinterpret_cast<const void*>(kern), C::SMEM);
  if (e != cudaSuccess) return e;
  CUtensorMap tmA, tmW;
  if (!make_map(&tmA, g.a, static_cast<uint64_t>(g.K), static_cast<uint64_t>(g.M), 128, C::BMT, true)) return cudaErrorInvalidValue;
  if (!make_map(&tmW, g.w, static_cast<uint64_t>(g.K) * WBITS / 8, static_cast<uint64_t>(g.N), WBITS == 4 ? 64 : 128,
                C::W_ROWS_PART, WBITS == 8))
    return cudaErrorInvalidValue;
  cudaLaunchAttribute attr[2];
  const int mt = (g.M + C::BMT - 1) / C::BMT;
  cudaLaunchConfig_t cfg = launch_config(dim3((mt + CM - 1) / CM * CM, (g.N + C::BNT - 1) / C::BNT, split),
                                         dim3(C::NTH, 1, 1), C::SMEM, stream, pdl, attr);
  if constexpr (CM > 1) {  // token tiles past M (grid rounded up to whole clusters) are zero-filled
    attr[cfg.numAttrs].id = cudaLaunchAttributeClusterDimension;
    attr[cfg.numAttrs].val.clusterDim.x = CM;
    attr[cfg.numAttrs].val.clusterDim.y = 1;
    attr[cfg.numAttrs].val.clusterDim.z = 1;
    ++cfg.numAttrs;
  }
  return cudaLaunchKernelEx(&cfg, kern, g, tmA, tmW, split, ws, ctr);
}

// Instantiated tiles (wgm, wgn, bn): six without a cluster, the three largest also with CM = 2.
// INT4 weights: U = 0 (consumers unpack, version 3) or U = 1 (unpacker warps, version 4; clusters
// always use it); int8 weights have nothing to unpack (U = 0). visit_tile is the single list: it
// calls f(Tile<...>{}) for the instance c names and says whether there is one (split-K is for the
// cluster-free kernel); the launcher and wgmma_has_instance both go through it.
template <int WGM_, int WGN_, int BN_, int CM_>
struct Tile {
  static constexpr int WGM = WGM_, WGN = WGN_, BN = BN_, CM = CM_;
};
template <typename F>
bool visit_tile(WgmmaCfg c, F&& f) {
  const auto is = [&](int wgm, int wgn, int bn) { return c.wgm == wgm && c.wgn == wgn && c.bn == bn; };
  if (c.cm == 2) {
    if (c.split != 1) return false;
    if (is(2, 1, 256)) return f(Tile<2, 1, 256, 2>{}), true;
    if (is(2, 1, 128)) return f(Tile<2, 1, 128, 2>{}), true;
    if (is(1, 2, 128)) return f(Tile<1, 2, 128, 2>{}), true;
    return false;
  }
  if (c.cm != 1) return false;
  if (is(2, 1, 256)) return f(Tile<2, 1, 256, 1>{}), true;
  if (is(2, 1, 128)) return f(Tile<2, 1, 128, 1>{}), true;
  if (is(1, 2, 128)) return f(Tile<1, 2, 128, 1>{}), true;
  if (is(1, 2, 64)) return f(Tile<1, 2, 64, 1>{}), true;
  if (is(1, 1, 128)) return f(Tile<1, 1, 128, 1>{}), true;
  if (is(1, 1, 64)) return f(Tile<1, 1, 64, 1>{}), true;
  return false;
}

template <int WBITS, int U>
cudaError_t launch_tiles(const GemmArgs& g, WgmmaCfg c, int* ws, int* ctr, cudaStream_t st, bool pdl) {
  cudaError_t r = cudaErrorInvalidValue;
  visit_tile(c, [&](auto t) {
    using T = decltype(t);
    r = launch_t<WBITS, T::WGM, T::WGN, T::BN, T::CM, U>(g, c.split, ws, ctr, st, pdl);
  });
  return r;
}

// ---------------------------------------------------------------------------------------------
// Register-A variant for INT4 weights (kind 10): the operands swap sides. Weight rows are
// wgmma's M side (64 per consumer warpgroup) and come from registers; tokens are its N side (BT
// per CTA, 16 / 32 / 48 / 64 / 128 / 256) and come from shared memory as above (TMA, 128-byte
// swizzle, K-major). At a few tokens this is a weight-streaming kernel like the small-M one, with
// wgmma's 64-row tiles in place of mma.sync's 16-row ones.
// Each consumer thread reads its A fragment for a 128-channel chunk straight from the packed
// weight tile: per row and k32 step one 16-byte load holds the row's 32 channels, of which the
// fragment takes channels 4t..4t+3 (register 0 / 1) and 16+4t..16+4t+3 (register 2 / 3), i.e.
// bytes 2t, 2t+1 and 8+2t, 9+2t of the packed piece (two nibbles per byte, low nibble first);
// one byte permute gathers them and unpack8_x16 spreads them to 16 * code per byte, in the
// fragment's natural k order (so the activation tile is read as it lands). Nothing is written
// back to shared memory, so there is no unpack ring, proxy fence or consumer barrier per stage:
// the version-3 kernel's per-stage costs at medium M (docs/kernels.md). The accumulator is
// (weight row, token), so the epilogue writes the transpose of the version-3 kernel's: the same
// epi_int per element, the same bits.
// Persistent variant (P, kind 11): a grid of at most one CTA per SM walks the tiles t = blockIdx.x,
// blockIdx.x + gridDim.x, ... (token tiles fastest, so CTAs running at once share weight rows in
// L2); the producer runs on into the next tile's stages while the consumers finish the last one,
// and the ring's slots and phases count on across tiles. The epilogue then cannot borrow the ring:
// it stages 64 tokens at a time in a region of its own, outside it.
template <int WGN, int BT, bool P = false>
struct RaTr {
  static_assert(WGN >= 1 && WGN <= 3, "consumer warpgroups along the weight rows");
  static constexpr int FUSED_SEG = 8;  // fused prologue: 8-channel segments a consumer thread, K <= 64 CTH
  static_assert(!P || WGN == 2, "the persistent tiles have two consumer warpgroups");
  static_assert(WGN < 3 || BT <= 128, "three consumers: their accumulators must fit 152 registers a thread");
  static_assert(BT == 16 || BT == 32 || BT == 48 || BT == 64 || BT == 128 || BT == 256, "tokens per CTA");
  static constexpr int NC = WGN;
  static constexpr int NTH = 128 * (NC + 1);
  static constexpr int CTH = 128 * NC;
  static constexpr int BNT = 64 * WGN;                // weight rows per CTA
  static constexpr int ACT_BYTES = BT * 128;          // one 128-channel chunk of BT tokens
  static constexpr int W_BYTES = BNT * 64;            // packed INT4 rows of the chunk
  static constexpr int STAGE = ACT_BYTES + W_BYTES;   // a multiple of 1024: slots stay 1024-aligned
  // Epilogue staging: float32 [token][row] per consumer warpgroup, 68 floats a token (64 rows + 4:
  // the four token pairs of a quad's stores land in different banks); all BT tokens in the drained
  // ring, or (P) 64 at a time in EPI_OWN bytes after it.
  static constexpr int EPI_LD = 68;
  static constexpr int EPI_T = P ? 64 : BT;
  static constexpr int EPI_BYTES = EPI_T * EPI_LD * 4;
  static constexpr int EPI_OWN = P ? NC * EPI_BYTES : 0;  // a multiple of 1024 (17 KB a consumer)
  static constexpr int BUDGET = 200 * 1024 - EPI_OWN;
  static constexpr int S0 = BUDGET / STAGE;
  static constexpr int STAGES = S0 > 8 ? 8 : (S0 < 2 ? 2 : S0);
  static constexpr int BAR_BYTES = 2 * STAGES * 8;    // full[STAGES], empty[STAGES]
  static constexpr int SMEM = STAGES * STAGE + EPI_OWN + 1024 + BAR_BYTES;
  static constexpr int ACC = BT / 2;
  // stages a consumer converts and issues between two waits for its wgmmas (2 where n <= 64)
  static constexpr int SB = BT <= 64 ? 2 : 1;
  static_assert(STAGES >= 2 * SB, "a batch's successor is loaded before the batch is released");
  static_assert(P || NC * EPI_BYTES <= STAGES * STAGE, "the epilogue tile fits the ring");
  static_assert(BT % EPI_T == 0 && EPI_OWN % 1024 == 0, "whole staging pieces");
};

// f(integral_constant<int, I>) for I = 0 .. N-1, in order (compile-time indices into registers)
template <typename F, int... I>
FQ_DEV void static_for_impl(F&& f, std::integer_sequence<int, I...>) {
  (f(std::integral_constant<int, I>{}), ...);
}
template <int N, typename F>
FQ_DEV void static_for(F&& f) {
  static_for_impl(f, std::make_integer_sequence<int, N>{});
}

// This thread's A fragment registers {row g, row g + 8} x {k 4t.., k 16 + 4t..} of one k32 step
// from the 16-byte packed pieces of its two rows (v0: row g, v1: row g + 8).
FQ_DEV void ra_fragment(uint4 v0, uint4 v1, int t, uint32_t (&a)[4]) {
  const uint32_t sel = (t & 1) ? 0x7632u : 0x5410u;
  const uint32_t x0 = __byte_perm((t & 2) ? v0.y : v0.x, (t & 2) ? v0.w : v0.z, sel);
  const uint32_t x1 = __byte_perm((t & 2) ? v1.y : v1.x, (t & 2) ? v1.w : v1.z, sel);
  unpack8_x16(x0, a[0], a[2]);
  unpack8_x16(x1, a[1], a[3]);
}

// The fused prologue's quantizing part (FusedPrologue, api.h), run by the CTH consumer threads
// of a CTA before their main loop: take a ticket; a ticket below fp.ctas quantizes the rows
// ticket, ticket + ctas, ... with the prologue kernel's arithmetic (prologue_math.cuh), each row
// held in registers, SEG segments a thread; then the rows are published on fp.sync[1].
template <int CTH, int SEG>
FQ_DEV void fused_quantize_rows(const FusedPrologue& fp, int M, int K, int ct, int& s_ticket, float (&red)[2][32]) {
  const int lane = ct & 31;
  if (ct == 0) {
    pdl_wait();  // the previous launch's counters are reset and its writes visible
    s_ticket = atomicAdd(fp.sync, 1);
  }
  named_bar_sync(1, CTH);
  const int ticket = s_ticket;
  if (ticket >= fp.ctas) return;
  pdl_wait();  // x may be written by the previous kernel in the stream
  const __nv_bfloat16* x = static_cast<const __nv_bfloat16*>(fp.x);
  const int live = pro_live_segments(K, ct, CTH, SEG);
  int rows = 0;
  for (int row = ticket; row < M; row += fp.ctas, ++rows) {
    float v[SEG][8];
    pro_load<__nv_bfloat16, SEG>(x + static_cast<size_t>(row) * K, fp.inv_scale, K, 1, ct, CTH, live, v);
    float amax = pro_rotate_amax<SEG>(v, fp.beta, fp.norm, lane, live);
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) amax = fmaxf(amax, __shfl_xor_sync(0xffffffffu, amax, o));
    float* r = red[rows & 1];  // two buffers: a warp may start the next row while others read this one
    if (lane == 0) r[ct >> 5] = amax;
    named_bar_sync(1, CTH);
    float a = 0.f;
#pragma unroll
    for (int w = 0; w < CTH / 32; ++w) a = fmaxf(a, r[w]);
    const float d = pro_delta(a, fp.q, fp.clip, fp.use_clip);
    if (ct == 0) fp.delta[row] = d;
    pro_store_codes<SEG>(v, d, fp.q, fp.clip, fp.use_clip, fp.codes + static_cast<size_t>(row) * K, K, 1, ct, CTH, live);
  }
  // publish: every thread's codes ordered before the other CTAs' TMA (async proxy) reads; the
  // barrier, then one thread's GPU-scope fence and count make them (and delta) visible, as a grid
  // barrier does
  fence_proxy_async_global();
  named_bar_sync(1, CTH);
  if (ct == 0) {
    __threadfence();
    atomicAdd(fp.sync + 1, rows);
  }
}

// F: the fused prologue (FusedPrologue, api.h; not with P): the consumers quantize rows first,
// the producer's activation copies wait for all M rows, and the epilogue reads delta through L2.
template <int WGN, int BT, bool P, bool F = false>
__global__ void __launch_bounds__(128 * (WGN + 1), 1)
    wgmma_ra_kernel(GemmArgs g, const __grid_constant__ CUtensorMap tmA, const __grid_constant__ CUtensorMap tmW,
                    int split, int* __restrict__ ws, int* __restrict__ ctr, const FusedPrologue fp) {
#if defined(__CUDA_ARCH__) && defined(__CUDA_ARCH_FEAT_SM90_ALL)
  using C = RaTr<WGN, BT, P>;
  static_assert(!F || (!P && BT <= kFusedMaxTokens), "the fused prologue: unsplit tiles of at most 64 tokens");
  constexpr int STAGES = C::STAGES;
  extern __shared__ uint8_t smem_raw[];
  __shared__ int s_last;
  __shared__ int s_ticket;
  __shared__ float s_red[F ? 2 : 1][32];
  const uint32_t base = (smem_u32(smem_raw) + 1023u) & ~1023u;
  // ring, then (P) the epilogue's own staging, then full[s] at +8s, empty[s] at +8(STAGES+s)
  const uint32_t bar_base = base + STAGES * C::STAGE + C::EPI_OWN;

  const int tid = threadIdx.x;
  const int wg = tid >> 7;
  const int M = g.M, N = g.N, K = g.K;
  // This CTA's tiles: its one (blockIdx.x: tokens, blockIdx.y: weight rows), or (P) tiles
  // tile0, tile0 + tstep, ... of the mt x nt, token tiles fastest.
  const int mt = (M + BT - 1) / BT;
  const int ntiles = P ? mt * ((N + C::BNT - 1) / C::BNT) : 1;
  const int tile0 = P ? static_cast<int>(blockIdx.x) : 0;
  const int tstep = P ? static_cast<int>(gridDim.x) : 1;
  auto tile_m0 = [&](int t) { return P ? (t % mt) * BT : static_cast<int>(blockIdx.x) * BT; };         // tokens
  auto tile_n0 = [&](int t) { return P ? (t / mt) * C::BNT : static_cast<int>(blockIdx.y) * C::BNT; };  // weight rows
  const int K_all = (K + 127) / 128;
  const int rank = blockIdx.z;
  const int c0 = (rank * K_all) / split;
  const int KC = ((rank + 1) * K_all) / split - c0;

  if (tid == 0) {
    for (int s = 0; s < STAGES; ++s) {
      mbar_init(bar_base + 8 * s, 1);                  // one arrive.expect_tx per fill
      mbar_init(bar_base + 8 * (STAGES + s), 4 * C::NC);  // one arrival per consumer warp
    }
  }
  __syncthreads();
  pdl_trigger();

  if (wg == 0) {
    // ------------------------------- producer ----------------------------------------------------
    if constexpr (C::NC >= 2) setmaxnreg_dec<40>();
    if (tid == 0) {
      tma_prefetch_desc(&tmA);
      tma_prefetch_desc(&tmW);
      int it = 0;  // stages issued, over all tiles: ring slot it % STAGES, filled for the (it / STAGES)-th time
      for (int t = tile0; t < ntiles; t += tstep) {
        const int m0 = tile_m0(t), n0 = tile_n0(t);
        int s = 0;
        if (it == 0) {  // the first tile: its first stages' weights before the wait for the previous kernel
          const int n_first = KC < STAGES ? KC : STAGES;
          for (; s < n_first; ++s) {  // weights do not depend on the previous kernel
            mbar_arrive_expect_tx(bar_base + 8 * s, C::STAGE);
            tma_load_2d(base + s * C::STAGE + C::ACT_BYTES, &tmW, (c0 + s) * 64, n0, bar_base + 8 * s);
          }
          pdl_wait();
          if constexpr (F) {  // the codes come from this launch's quantizing CTAs
            wait_count(fp.sync + 1, M);
            fence_proxy_async_global();
          }
          for (int f = 0; f < n_first; ++f) tma_load_2d(base + f * C::STAGE, &tmA, (c0 + f) * 128, m0, bar_base + 8 * f);
          it = n_first;
        }
        for (; s < KC; ++s, ++it) {
          const int slot = it % STAGES;
          if (it >= STAGES) mbar_wait(bar_base + 8 * (STAGES + slot), static_cast<uint32_t>((it / STAGES - 1) & 1));
          mbar_arrive_expect_tx(bar_base + 8 * slot, C::STAGE);
          tma_load_2d(base + slot * C::STAGE + C::ACT_BYTES, &tmW, (c0 + s) * 64, n0, bar_base + 8 * slot);
          tma_load_2d(base + slot * C::STAGE, &tmA, (c0 + s) * 128, m0, bar_base + 8 * slot);
        }
      }
    }
  } else {
    // ------------------------------- consumers ---------------------------------------------------
    // 128 x 40 producer registers + consumers' share of the 64 K: 232 each of two, 152 each of three
    if constexpr (C::NC == 2) setmaxnreg_inc<232>();
    if constexpr (C::NC == 3) setmaxnreg_inc<152>();
    const int c = wg - 1;
    const int lane = tid & 31, warp_in_wg = (tid >> 5) & 3;
    const int g8 = lane >> 2, t4 = lane & 3;
    // this thread's weight rows inside the tile: g8 and g8 + 8 of its warp's 16 (64 bytes a row)
    const uint32_t wrow = C::ACT_BYTES + (c * 64 + warp_in_wg * 16 + g8) * 64;
    int acc[C::ACC];  // not initialised: the first wgmma runs with scale-d = 0
    // The packed pieces of the next batch of SB stages are loaded while this batch's wgmmas run;
    // the A registers are only written (ra_fragment) once those have retired: ptxas serializes
    // every wgmma of a kernel that defines wgmma input registers while a wgmma is in flight
    // (C7513), even registers the in-flight ones do not read. So each batch pays one wgmma
    // pipeline drain: at a few tokens (wgmma n <= 64, a short instruction) two stages a batch
    // halve those drains; the other consumer warpgroup (wgn = 2) keeps the tensor cores busy
    // while this one converts.
    if constexpr (F) fused_quantize_rows<C::CTH, C::FUSED_SEG>(fp, M, K, tid - 128, s_ticket, s_red);
    constexpr int SB = C::SB;
    uint4 raw[SB][2][4];
    int gb = 0;  // the current tile's first stage in the count over all tiles (its stage s: ring slot (gb + s) % STAGES)
    auto load_raw = [&](int s, int i) {  // stage s's packed pieces of this thread's rows into raw[i]
      const int slot = (gb + s) % STAGES;
      mbar_wait(bar_base + 8 * slot, static_cast<uint32_t>(((gb + s) / STAGES) & 1));
      const uint32_t sb = base + slot * C::STAGE + wrow;
#pragma unroll
      for (int kk = 0; kk < 4; ++kk) {
        raw[i][0][kk] = lds128(sb + 16 * kk);
        raw[i][1][kk] = lds128(sb + 512 + 16 * kk);
      }
    };
    // NS stages from s (raw[0..NS) hold them): convert, issue, load the next batch, retire, release.
    // Stage s + 2 SB - 1 is loaded before stages s.. are released: STAGES >= 2 SB (RaTr).
    auto batch = [&](auto ns, int s) {
      constexpr int NS = decltype(ns)::value;
      uint32_t a[NS][4][4];
#pragma unroll
      for (int i = 0; i < NS; ++i)
#pragma unroll
        for (int kk = 0; kk < 4; ++kk) ra_fragment(raw[i][0][kk], raw[i][1][kk], t4, a[i][kk]);
      wgmma_fence();  // the A registers were just written
#pragma unroll
      for (int i = 0; i < NS; ++i) {
        const uint64_t db = desc_sw128(base + ((gb + s + i) % STAGES) * C::STAGE);
#pragma unroll
        for (int kk = 0; kk < 4; ++kk)  // +32 bytes per k32 step inside the swizzled 128-byte rows
          WgmmaS8RA<BT>::mma(acc, a[i][kk], db + 2 * kk, (s + i > 0 || kk > 0) ? 1 : 0);
      }
      wgmma_commit();
#pragma unroll
      for (int i = 0; i < SB; ++i)
        if (s + NS + i < KC) load_raw(s + NS + i, i);
      wgmma_wait<0>();
      if (lane == 0) {
#pragma unroll
        for (int i = 0; i < NS; ++i) mbar_arrive(bar_base + 8 * (STAGES + (gb + s + i) % STAGES));  // tiles read
      }
    };
    for (int t = tile0; t < ntiles; t += tstep, gb += KC) {
      const int m0 = tile_m0(t), n0 = tile_n0(t);
      for (int i = 0; i < SB && i < KC; ++i) load_raw(i, i);
      int s = 0;
      for (; s + SB <= KC; s += SB) batch(std::integral_constant<int, SB>{}, s);
      if constexpr (SB > 1) {
        if (s < KC) batch(std::integral_constant<int, 1>{}, s);  // an odd chunk count: one stage left
      }
      fence_operand(acc);
      if constexpr (F) {
        // every row published (one thread waits; the barrier orders the others after it); then this
        // CTA is done with the counters, and the last CTA of the launch to get here resets them (all
        // others have passed every wait: their producers waited before the copies their consumers read)
        if (tid == 128) wait_count(fp.sync + 1, M);
        named_bar_sync(1, C::CTH);
        if (tid == 128 && atomicAdd(fp.sync + 2, 1) == static_cast<int>(gridDim.x * gridDim.y * gridDim.z) - 1) {
          atomicExch(fp.sync, 0);
          atomicExch(fp.sync + 1, 0);
          atomicExch(fp.sync + 2, 0);
        }
      }
      // split-K: the last CTA of the tile holds the whole sums and runs the epilogue (P: no split)
      if (split > 1 && !split_k_reduce<C::ACC, C::CTH>(acc, ws, ctr, split, rank, tid - 128, s_last)) return;
      if (t == tile0) pdl_wait();  // delta comes from the preceding kernel (already complete: the producer waited)

      // ---- epilogue: acc[4j + e] = (row n, token 8j + 2t + e), acc[4j + 2 + e] = (row n + 8, same).
      // Through shared memory, so that the stores to `out` [M, N] are whole pieces of token rows:
      // written directly, a warp's store held 2-byte outputs of four token rows (16 bytes each).
      // Warpgroup c stages its 64 rows x EPI_T tokens at c * EPI_BYTES, each value epi_int of its
      // sum (the same float32, rounded to the output type by the same conversion), then stores them.
      // In the ring (not P) every consumer's wgmmas must have retired first: both warpgroups pass
      // barrier 3. In its own region (P) the warpgroup's last stores from there must be done.
      if constexpr (!P) named_bar_sync(3, C::CTH);
      const uint32_t stg = base + (P ? STAGES * C::STAGE : 0) + c * C::EPI_BYTES;
      const int r = warp_in_wg * 16 + g8;  // this thread's rows r, r + 8 of the warpgroup's 64
      const int n = n0 + c * 64 + r;
      const bool nok0 = n < N, nok1 = n + 8 < N;
      const bool has_bias = g.bias != nullptr;
      const float s0 = nok0 ? g.w_scale[n] : 0.f, s1 = nok1 ? g.w_scale[n + 8] : 0.f;
      const float b0 = (has_bias && nok0) ? g.bias[n] : 0.f, b1 = (has_bias && nok1) ? g.bias[n + 8] : 0.f;
      static_for<BT / C::EPI_T>([&](auto piece) {  // tokens [EPI_T * piece, EPI_T * (piece + 1)) of the tile
        constexpr int J0 = decltype(piece)::value * (C::EPI_T / 8);
        if constexpr (P) named_bar_sync(4 + c, 128);  // the staging area's last reads are done
#pragma unroll
        for (int jj = 0; jj < C::EPI_T / 8; ++jj) {
          const int j = J0 + jj;
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            const int tt = 8 * jj + 2 * t4 + e;  // the token's place in this piece
            const int tok = m0 + 8 * j + 2 * t4 + e;
            // tokens past M are never stored; F: delta was written during this launch (L2, not the read-only path)
            const float d = (tok < M) ? (F ? __ldcg(g.delta + tok) : g.delta[tok]) : 0.f;
            const uint32_t at = stg + static_cast<uint32_t>(tt * C::EPI_LD + r) * 4u;
            sts32(at, epi_int(acc[4 * j + e] >> 4, d, s0, b0, has_bias));
            sts32(at + 32u, epi_int(acc[4 * j + 2 + e] >> 4, d, s1, b1, has_bias));
          }
        }
        named_bar_sync(4 + c, 128);  // this warpgroup's piece is staged
        // 16 threads a token row: a warp stores two token rows of 64 outputs (128 bytes each in bf16)
        store_staged<16, C::EPI_T, C::EPI_LD>(g, stg, tid & 127, m0 + 8 * J0, n0 + c * 64);
      });
    }
  }
#else
  (void)g;
  (void)tmA;
  (void)tmW;
  (void)split;
  (void)ws;
  (void)ctr;
  (void)fp;
  __trap();
#endif
}

// The SMs of the current device (the persistent grid's size), looked up once per device.
int current_sms() {
  static int sms[64] = {};
  int dev = 0;
  if (cudaGetDevice(&dev) != cudaSuccess || dev < 0 || dev >= 64) return 0;
  if (sms[dev] == 0 && cudaDeviceGetAttribute(&sms[dev], cudaDevAttrMultiProcessorCount, dev) != cudaSuccess) sms[dev] = 0;
  return sms[dev];
}

template <int WGN, int BT, bool P, bool F = false>
cudaError_t launch_ra_t(const GemmArgs& g, int split, int* ws, int* ctr, cudaStream_t stream, bool pdl,
                        const FusedPrologue& fp = FusedPrologue{}) {
  using C = RaTr<WGN, BT, P>;
  auto kern = wgmma_ra_kernel<WGN, BT, P, F>;
  cudaError_t e = set_smem_once(reinterpret_cast<const void*>(kern), C::SMEM);
  if (e != cudaSuccess) return e;
  CUtensorMap tmA, tmW;
  if (!make_map(&tmA, g.a, static_cast<uint64_t>(g.K), static_cast<uint64_t>(g.M), 128, BT, true)) return cudaErrorInvalidValue;
  if (!make_map(&tmW, g.w, static_cast<uint64_t>(g.K) / 2, static_cast<uint64_t>(g.N), 64, C::BNT, false))
    return cudaErrorInvalidValue;
  cudaLaunchAttribute attr[1];
  const int mt = (g.M + BT - 1) / BT, nt = (g.N + C::BNT - 1) / C::BNT;
  dim3 grid(mt, nt, split);
  if constexpr (P) {  // one CTA per SM at most (one fits an SM), each walking its tiles
    const int sms = current_sms();
    if (split != 1 || sms <= 0) return cudaErrorInvalidValue;
    grid = dim3(static_cast<unsigned>(mt * nt < sms ? mt * nt : sms), 1, 1);
  }
  if constexpr (F) {
    if (fp.ctas < 1 || static_cast<unsigned>(fp.ctas) > grid.x * grid.y * grid.z || fp.ctas > current_sms())
      return cudaErrorInvalidValue;
  }
  const cudaLaunchConfig_t cfg = launch_config(grid, dim3(C::NTH, 1, 1), C::SMEM, stream, pdl, attr);
  return cudaLaunchKernelEx(&cfg, kern, g, tmA, tmW, split, ws, ctr, fp);
}

// The fused-prologue instances (F): one or two consumer warpgroups, 16 / 32 / 48 / 64 tokens a tile.
template <typename F>
bool visit_ra_fused_tile(WgmmaCfg c, F&& f) {
  if (c.wgm != 1 || c.cm != 1 || c.persist || c.unpackers || !c.ra || c.wgn < 1 || c.wgn > 2) return false;
  using I = std::integral_constant<int, 1>;
  using II = std::integral_constant<int, 2>;
  switch (c.bn) {
    case 16: return c.wgn == 1 ? (f(I{}, std::integral_constant<int, 16>{}), true) : (f(II{}, std::integral_constant<int, 16>{}), true);
    case 32: return c.wgn == 1 ? (f(I{}, std::integral_constant<int, 32>{}), true) : (f(II{}, std::integral_constant<int, 32>{}), true);
    case 48: return c.wgn == 1 ? (f(I{}, std::integral_constant<int, 48>{}), true) : (f(II{}, std::integral_constant<int, 48>{}), true);
    case 64: return c.wgn == 1 ? (f(I{}, std::integral_constant<int, 64>{}), true) : (f(II{}, std::integral_constant<int, 64>{}), true);
    default: return false;
  }
}

// The persistent register-A instances (kind 11): two consumer warpgroups, 64 / 128 / 256 tokens a tile.
template <typename F>
bool visit_ra_persistent_tile(WgmmaCfg c, F&& f) {
  if (c.wgm != 1 || c.cm != 1 || c.wgn != 2 || c.split != 1) return false;
  if (c.bn == 64) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 64>{}), true;
  if (c.bn == 128) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 128>{}), true;
  if (c.bn == 256) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 256>{}), true;
  return false;
}

// The register-A instances: (wgn, bn) = consumer warpgroups along the weight rows, tokens per CTA.
template <typename F>
bool visit_ra_tile(WgmmaCfg c, F&& f) {
  if (c.wgm != 1 || c.cm != 1) return false;
  if (c.wgn == 1 && c.bn == 16) return f(std::integral_constant<int, 1>{}, std::integral_constant<int, 16>{}), true;
  if (c.wgn == 1 && c.bn == 32) return f(std::integral_constant<int, 1>{}, std::integral_constant<int, 32>{}), true;
  if (c.wgn == 1 && c.bn == 48) return f(std::integral_constant<int, 1>{}, std::integral_constant<int, 48>{}), true;
  if (c.wgn == 2 && c.bn == 16) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 16>{}), true;
  if (c.wgn == 2 && c.bn == 32) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 32>{}), true;
  if (c.wgn == 2 && c.bn == 48) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 48>{}), true;
  if (c.wgn == 1 && c.bn == 64) return f(std::integral_constant<int, 1>{}, std::integral_constant<int, 64>{}), true;
  if (c.wgn == 1 && c.bn == 128) return f(std::integral_constant<int, 1>{}, std::integral_constant<int, 128>{}), true;
  if (c.wgn == 1 && c.bn == 256) return f(std::integral_constant<int, 1>{}, std::integral_constant<int, 256>{}), true;
  if (c.wgn == 2 && c.bn == 64) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 64>{}), true;
  if (c.wgn == 2 && c.bn == 128) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 128>{}), true;
  if (c.wgn == 2 && c.bn == 256) return f(std::integral_constant<int, 2>{}, std::integral_constant<int, 256>{}), true;
  // three consumers (192 weight rows a CTA): one more instruction stream to cover the other two's
  // A-fragment conversions, each of which drains that warpgroup's wgmmas (docs/kernels.md)
  if (c.wgn == 3 && c.bn == 64) return f(std::integral_constant<int, 3>{}, std::integral_constant<int, 64>{}), true;
  if (c.wgn == 3 && c.bn == 128) return f(std::integral_constant<int, 3>{}, std::integral_constant<int, 128>{}), true;
  return false;
}

}  // namespace

bool wgmma_has_instance(WgmmaCfg c) {
  if (c.split < 1) return false;
  if (c.persist) return c.ra && visit_ra_persistent_tile(c, [](auto, auto) {});
  return c.ra ? visit_ra_tile(c, [](auto, auto) {}) : visit_tile(c, [](auto) {});
}

bool wgmma_fused_fits(WgmmaCfg c, int M, int K) {
  if (M < 1 || M > kFusedMaxTokens || K <= 0 || K % 32 != 0 || c.split < 1 || c.split > (K + 127) / 128) return false;
  if (K > 64 * 128 * c.wgn) return false;  // RaTr::FUSED_SEG segments of 8 channels a consumer thread
  return visit_ra_fused_tile(c, [](auto, auto) {});
}

size_t wgmma_grid_ctas(int M, int N, WgmmaCfg c) { return wgmma_tiles(M, N, c) * c.split; }

cudaError_t launch_wgmma_fused(const GemmArgs& g, const FusedPrologue& fp, WgmmaCfg cfg, int* ws, int* ctr,
                               cudaStream_t stream, bool pdl) {
  if (g.M == 0 || g.N == 0) return cudaSuccess;
  if (!wgmma_fused_fits(cfg, g.M, g.K)) return cudaErrorInvalidValue;
  if (cfg.split > 1 && (ws == nullptr || ctr == nullptr)) return cudaErrorInvalidValue;
  if (fp.sync == nullptr || fp.x == nullptr || fp.codes != g.a || fp.delta != g.delta) return cudaErrorInvalidValue;
  cudaError_t r = cudaErrorInvalidValue;
  visit_ra_fused_tile(cfg, [&](auto wgn, auto bt) {
    r = launch_ra_t<decltype(wgn)::value, decltype(bt)::value, false, true>(g, cfg.split, ws, ctr, stream, pdl, fp);
  });
  return r;
}

bool wgmma_compiled() {
  cudaFuncAttributes attr;
  if (cudaFuncGetAttributes(&attr, wgmma_kernel<8, 1, 1, 64, 1, 0>) != cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  return attr.binaryVersion >= 90;
}

size_t wgmma_tiles(int M, int N, WgmmaCfg c) {
  // register-A: bn tokens x 64 wgn weight rows per CTA; otherwise 64 wgm tokens x bn wgn rows
  const int bmt = c.ra ? c.bn : 64 * c.wgm, bnt = c.ra ? 64 * c.wgn : c.bn * c.wgn;
  return static_cast<size_t>((M + bmt - 1) / bmt) * ((N + bnt - 1) / bnt);
}
size_t wgmma_workspace_words(int M, int N, WgmmaCfg c) {
  if (c.split <= 1) return 0;
  return wgmma_tiles(M, N, c) * c.split * static_cast<size_t>(64 * c.wgm) * (c.bn * c.wgn);  // tile area, either kind
}

cudaError_t launch_wgmma(const GemmArgs& g, int wbits, WgmmaCfg cfg, int* ws, int* ctr, cudaStream_t stream, bool pdl) {
  if (g.M == 0 || g.N == 0) return cudaSuccess;
  if (g.K % 32 != 0 || g.K <= 0) return cudaErrorInvalidValue;
  if (cfg.split < 1 || cfg.split > (g.K + 127) / 128) return cudaErrorInvalidValue;
  if (cfg.split > 1 && (ws == nullptr || ctr == nullptr)) return cudaErrorInvalidValue;
  if (cfg.persist && !cfg.ra) return cudaErrorInvalidValue;  // only the register-A kernel has a persistent form
  if (cfg.ra) {  // register-A: INT4 weights only, no cluster, no unpacker warps
    if (wbits != 4 || cfg.unpackers) return cudaErrorInvalidValue;
    cudaError_t r = cudaErrorInvalidValue;
    if (cfg.persist) {
      visit_ra_persistent_tile(cfg, [&](auto wgn, auto bt) {
        r = launch_ra_t<decltype(wgn)::value, decltype(bt)::value, true>(g, cfg.split, ws, ctr, stream, pdl);
      });
      return r;
    }
    visit_ra_tile(cfg, [&](auto wgn, auto bt) {
      r = launch_ra_t<decltype(wgn)::value, decltype(bt)::value, false>(g, cfg.split, ws, ctr, stream, pdl);
    });
    return r;
  }
  if (wbits == 4) {
    if (cfg.cm == 1 && !cfg.unpackers) return launch_tiles<4, 0>(g, cfg, ws, ctr, stream, pdl);
    return launch_tiles<4, 1>(g, cfg, ws, ctr, stream, pdl);
  }
  if (wbits == 8) return launch_tiles<8, 0>(g, cfg, ws, ctr, stream, pdl);
  return cudaErrorInvalidValue;
}

}  // namespace fqk
