// Host-side launch API of the FoldQuantVLA CUDA kernels. Plain C++ (no torch headers), so the
// .cu files compile quickly for every architecture; kernels/src/bindings.cpp wraps these in
// torch custom ops (namespace fq). All pointers are device pointers; every launcher returns the
// cudaError_t of its launch (cudaErrorInvalidValue for unsupported arguments).
#pragma once

#include <cstdint>
#include <cuda_runtime.h>

namespace fqk {

enum InDType : int { IN_BF16 = 0, IN_F16 = 1, IN_F32 = 2 };

constexpr int kPrologueMaxK = 8 * 8 * 512;  // 32768 channels per token row
constexpr int kMaxBeta = 256;

struct PrologueArgs {
  const void* x;            // [M, K] bf16 / fp16 / fp32, row-major contiguous
  int x_dtype;              // InDType
  const float* inv_scale;   // [K] or nullptr (fold-before diagonal, multiplied in)
  int8_t* codes;            // [M, K]
  float* delta;             // [M]
  int M, K;
  int beta;                 // 0 = no rotation, else a power of two <= 256 dividing K
  int q;                    // 7 or 127
  float clip;               // float32(r)
  int use_clip;             // r != 1
  float norm;               // float32(beta ** -0.5)
  int vec_ok;               // 16-byte aligned rows (K % 8 == 0 and aligned pointers)
};

struct GemmArgs {
  const int8_t* a;          // activation codes [M, K] int8
  const float* delta;       // [M]
  const void* w;            // weight codes: int4 packed [N, K/2] (documented layout) or int8 [N, K]
  const float* w_scale;     // [N]
  const float* bias;        // [N] or nullptr
  void* out;                // [M, N]
  int out_dtype;            // OutDType (common.cuh): 0 bf16, 1 fp16, 2 fp32
  int M, N, K;              // K % 32 == 0 (callers pad otherwise)
};

// Small-M GEMM (weights as the MMA's M side, tokens as its N side).
//   wbits 4 or 8; s4: use the native INT4 MMA (sm_80..89; software path on sm_90);
//   nt: 8-token tiles per CTA (1 [W4A16 only], 2, 4, 8); wr: 16-row weight tiles per CTA (1, 2, 4;
//   the 8 warps split K into 8 / wr slices); split: CTAs along K (> 1 needs a workspace of
//   skinny_workspace_words() int32 and a zeroed ticket counter per tile, skinny_tiles()).
// lean: the stage loads issued from per-thread pointers computed once (kind 9; W4A16 through w4a16_cfg)
struct SkinnyCfg { int nt, wr, split, stages, lean; };
// Whether launch_skinny / launch_w4a16 hold the (nt, wr) instance (wbits 4, 8 or 16 for W4A16).
bool skinny_has_instance(int wbits, int nt, int wr, bool lean);
size_t skinny_workspace_words(int M, int N, SkinnyCfg c);
size_t skinny_tiles(int M, int N, SkinnyCfg c);
// Resident-activation small-M kernel (one token group, M <= 8 nt; cfg.split = CTAs, 0 = one wave).
bool skinny_resident_fits(int M, int K, int wbits, SkinnyCfg cfg);
bool skinny_resident_has_instance(int nt, int wr);
cudaError_t launch_skinny_resident(const GemmArgs& g, int wbits, bool s4, SkinnyCfg cfg, cudaStream_t stream, bool pdl);
cudaError_t launch_skinny(const GemmArgs& g, int wbits, bool s4, SkinnyCfg cfg, int* ws, int* ctr,
                          cudaStream_t stream, bool pdl);

// Medium-M GEMM on sm_90a: warp-specialized (one producer warpgroup issuing cp.async into a
// ring of 128-byte-swizzled stages, mbarrier handshakes) + wgmma consumers, tokens as the MMA's
// M side. CTA tile: 64 * wgm tokens x bn * wgn weight rows (wgm * wgn consumer warpgroups).
// Supported (wgm, wgn, bn): (2,1,256) (2,1,128) (1,2,128) (1,2,64) (1,1,128) (1,1,64).
// cm: CTAs per cluster along M (1 or 2); unpackers: INT4 unpacked by warps of the producer
// warpgroup (version 4) instead of by the consumers (version 3); clusters always use them.
// split: CTAs along K (cm = 1 only; > 1 needs a workspace of wgmma_workspace_words() int32 and a
// zeroed ticket counter per tile, wgmma_tiles(), like the small-M kernel).
// ra: INT4 weights as the register operand (weight rows on wgmma's M side, 64 per consumer
// warpgroup, read from the packed tile into registers; tokens on its N side from shared memory):
// CTA tile bn tokens x 64 * wgn weight rows, (wgn, bn) in {1, 2} x {16, 32, 48, 64, 128, 256}, wgm = 1,
// cm = 1.
// ra: the register-A kernel (kind 10); persist: its persistent form (kind 11, split 1 only)
struct WgmmaCfg { int wgm, wgn, bn; int cm = 1; bool unpackers = false; int split = 1; bool ra = false; bool persist = false; };
bool wgmma_has_instance(WgmmaCfg c);  // the tile, cluster and split exist (any wbits)
size_t wgmma_workspace_words(int M, int N, WgmmaCfg c);
size_t wgmma_tiles(int M, int N, WgmmaCfg c);
cudaError_t launch_wgmma(const GemmArgs& g, int wbits, WgmmaCfg cfg, int* ws, int* ctr, cudaStream_t stream, bool pdl);
bool wgmma_compiled();  // true when the binary holds sm_90a code

// The register-A GEMM with the runtime prologue fused in (one launch instead of prologue + GEMM):
// the GEMM's own CTAs quantize the bf16 rows x into g.a / g.delta before any CTA reads them. The
// first `ctas` CTAs to start (tickets from sync[0]) each quantize the rows ticket, ticket + ctas,
// ...; every CTA's producer streams its first weight stages meanwhile and loads activation tiles
// once sync[1] counts all M rows; the last CTA to finish resets the three counters of `sync`
// (zero between launches, so launches on one device must not overlap: one stream at a time, as
// for the split-K tickets). ctas <= the SMs, so every quantizing CTA is resident eventually
// however many CTAs wait. Same bits as launch_prologue then launch_wgmma; measured slower than
// those two launches (docs/kernels.md), so fq::quant_linear takes it only with fuse=1.
struct FusedPrologue {
  const void* x;            // [M, K] bf16, row-major contiguous, 16-byte aligned
  const float* inv_scale;   // [K] or nullptr
  int8_t* codes;            // [M, K]: g.a
  float* delta;             // [M]: g.delta
  int beta, q;
  float clip;
  int use_clip;
  float norm;
  int* sync;                // 3 counters: tickets taken, rows published, CTAs finished
  int ctas;                 // CTAs that quantize rows, 1 <= ctas <= min(grid, SMs)
};
constexpr int kFusedMaxTokens = 64;
// Whether the fused form holds cfg's instance (kind 10, unsplit or split, wgn 1 or 2, <= 64 tokens
// a tile) for rows of K channels (K % 32 == 0, K <= 64 channels per consumer thread).
bool wgmma_fused_fits(WgmmaCfg cfg, int M, int K);
size_t wgmma_grid_ctas(int M, int N, WgmmaCfg cfg);
cudaError_t launch_wgmma_fused(const GemmArgs& g, const FusedPrologue& fp, WgmmaCfg cfg, int* ws, int* ctr,
                               cudaStream_t stream, bool pdl);

// Weight-only INT4 (W4A16): y = x (s_j q_j)^T + b with x bf16/fp16 [M, K], out like x.
struct W4A16Args {
  const void* x;            // [M, K]
  int x_dtype;              // IN_BF16 or IN_F16
  const uint8_t* w;         // [N, K/2] packed int4 (documented layout)
  const float* w_scale;     // [N]
  const float* bias;        // [N] or nullptr
  void* out;                // [M, N], dtype of x
  int M, N, K;              // K % 32 == 0
};
cudaError_t launch_w4a16(const W4A16Args& g, SkinnyCfg cfg, int* ws, int* ctr, cudaStream_t stream, bool pdl);

cudaError_t launch_prologue(const PrologueArgs& a, cudaStream_t stream, bool pdl);

}  // namespace fqk
