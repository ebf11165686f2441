// torch custom ops (namespace fq) over the launchers of api.h. Fake (meta) implementations are
// registered from Python (fq/kernels.py) so torch.compile can trace the ops; all ops allocate
// their outputs with the caching allocator and launch on the current stream, so they can be
// captured into CUDA graphs.
#include <ATen/ATen.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdlib>
#include <map>
#include <mutex>
#include <string>
#include <tuple>
#include <vector>

#include "api.h"

namespace {

using at::Tensor;

#ifndef FQ_BUILD_ARCHS
#define FQ_BUILD_ARCHS "unknown"
#endif

void check_cuda(cudaError_t e, const char* what) {
  TORCH_CHECK(e == cudaSuccess, "fq kernels: ", what, " failed: ", cudaGetErrorString(e));
}

int device_cc(const Tensor& t) {
  const cudaDeviceProp* p = at::cuda::getDeviceProperties(t.get_device());
  return p->major * 10 + p->minor;
}
int device_sms(const Tensor& t) { return at::cuda::getDeviceProperties(t.get_device())->multiProcessorCount; }

// Programmatic dependent launch (sm_90): on unless FQ_KERNELS_PDL=0.
// Read at every call so a benchmark can compare both (the choice is baked into a captured graph).
bool use_pdl(const Tensor& t) {
  const char* e = std::getenv("FQ_KERNELS_PDL");
  const bool on = e == nullptr || std::atoi(e) != 0;
  return on && device_cc(t) >= 90;
}

bool wgmma_ok(const Tensor& t) {
  static const int compiled = fqk::wgmma_compiled() ? 1 : 0;
  return compiled && device_cc(t) == 90;
}

bool aligned(const void* p, uintptr_t a) { return (reinterpret_cast<uintptr_t>(p) % a) == 0; }

int out_code(at::ScalarType s) {
  switch (s) {
    case at::kBFloat16: return 0;
    case at::kHalf: return 1;
    case at::kFloat: return 2;
    default: TORCH_CHECK(false, "fq kernels: out_dtype must be bfloat16, float16 or float32, got ", s);
  }
  return 0;
}

// ---------------------------------------------------------------------------------------------
// The checked inputs of a prologue (fq::prologue, and fq::quant_linear's first half): x contiguous,
// inv_scale float32 on x's device, and the launch arguments but for codes and delta.
struct PrologueIn {
  Tensor x, inv;
  fqk::PrologueArgs a{};
};
PrologueIn prologue_in(const Tensor& x_in, const c10::optional<Tensor>& inv_scale, int64_t beta, int64_t bits,
                       double clip_ratio, const char* name) {
  TORCH_CHECK(x_in.is_cuda() && x_in.dim() == 2, name, ": x must be a 2-D CUDA tensor [M, K]");
  TORCH_CHECK(x_in.scalar_type() == at::kBFloat16 || x_in.scalar_type() == at::kHalf ||
                  x_in.scalar_type() == at::kFloat,
              name, ": x must be bfloat16, float16 or float32, got ", x_in.scalar_type());
  TORCH_CHECK(bits == 4 || bits == 8, name, ": bits must be 4 or 8, got ", bits);
  TORCH_CHECK(clip_ratio > 0.0 && clip_ratio <= 1.0, name, ": clip ratio must lie in (0, 1], got ", clip_ratio);
  const int64_t M = x_in.size(0), K = x_in.size(1);
  TORCH_CHECK(beta == 0 || (beta > 0 && (beta & (beta - 1)) == 0 && beta <= fqk::kMaxBeta),
              name, ": beta must be 0 (no rotation) or a power of two <= ", fqk::kMaxBeta, ", got ", beta);
  TORCH_CHECK(beta == 0 || K % beta == 0, name, ": beta=", beta, " does not divide K=", K);
  TORCH_CHECK(K > 0 && K <= fqk::kPrologueMaxK, name, ": K must be in [1, ", fqk::kPrologueMaxK, "], got ", K);
  PrologueIn p;
  p.x = x_in.contiguous();
  if (inv_scale.has_value() && inv_scale->defined()) {
    p.inv = inv_scale->to(p.x.device(), at::kFloat).contiguous();
    TORCH_CHECK(p.inv.numel() == K, name, ": inv_scale has ", p.inv.numel(), " entries, expected ", K);
  }
  fqk::PrologueArgs& a = p.a;
  a.x = p.x.data_ptr();
  a.x_dtype = p.x.scalar_type() == at::kBFloat16 ? fqk::IN_BF16 : (p.x.scalar_type() == at::kHalf ? fqk::IN_F16 : fqk::IN_F32);
  a.inv_scale = p.inv.defined() ? p.inv.data_ptr<float>() : nullptr;
  a.M = static_cast<int>(M);
  a.K = static_cast<int>(K);
  a.beta = static_cast<int>(beta);
  a.q = bits == 4 ? 7 : 127;
  a.clip = static_cast<float>(clip_ratio);
  a.use_clip = clip_ratio != 1.0 ? 1 : 0;
  a.norm = beta > 0 ? static_cast<float>(std::pow(static_cast<double>(beta), -0.5)) : 1.0f;
  a.vec_ok = (K % 8 == 0) && aligned(a.x, 16) && (a.inv_scale == nullptr || aligned(a.inv_scale, 16));
  return p;
}

// The prologue kernel on checked inputs (under the caller's device guard): (codes, delta).
std::tuple<Tensor, Tensor> run_prologue(PrologueIn& p) {
  const int64_t M = p.a.M, K = p.a.K;
  Tensor codes = at::empty({M, K}, p.x.options().dtype(at::kChar));
  Tensor delta = at::empty({M}, p.x.options().dtype(at::kFloat));
  if (M == 0) return {codes, delta};
  p.a.codes = codes.data_ptr<int8_t>();
  p.a.delta = delta.data_ptr<float>();
  p.a.vec_ok = p.a.vec_ok && aligned(p.a.codes, 8);
  check_cuda(fqk::launch_prologue(p.a, at::cuda::getCurrentCUDAStream(), use_pdl(p.x)), "prologue launch");
  return {codes, delta};
}

std::tuple<Tensor, Tensor> prologue(const Tensor& x_in, const c10::optional<Tensor>& inv_scale, int64_t beta,
                                    int64_t bits, double clip_ratio) {
  PrologueIn p = prologue_in(x_in, inv_scale, beta, bits, clip_ratio, "fq::prologue");
  c10::cuda::CUDAGuard guard(x_in.device());
  return run_prologue(p);
}

// ---------------------------------------------------------------------------------------------
// Kernel choice. kind: 0 auto, 1 small-M kernel (s8 MMA for INT4), 2 small-M kernel with the
// native s4 MMA, 3 wgmma (sm_90a), 4 wgmma with 2-CTA clusters sharing the weight tile (multicast),
// 5 small-M kernel with the activations resident in shared memory (p2: CTAs, 0 = one wave), 6 the
// same with the native s4 MMA (tests of the sm_8x path), 8 kind 5 with a ring twice as deep.
// 7 wgmma with INT4 unpacked by producer-warpgroup warps (version 4), 9 kind 1 with the lean stage
// issue (per-thread copy pointers computed once; INT4 through the s8 MMA), 10 wgmma with the INT4
// weights as the register operand (weight rows on wgmma's M side; INT4 only), 11 kind 10's
// persistent form (one CTA per SM walking the tiles; two warpgroups, 64-256 tokens, no split). Auto dispatch uses
// kinds 1, 3 and, for INT4 above 64 tokens and at wide outputs or long K below, 10 (auto_choice);
// the others are chosen explicitly or by a dispatch table until a sweep shows where they win
// (docs/kernels.md).
// p0..p2: small-M (nt, wr, split), wgmma (wgm, wgn, bn), or for kinds 10, 11 (1, wgn, tokens per CTA);
// p3: the wgmma kinds' split-K (0: none).
// Tuned on the H100 sweeps (docs/kernels.md, "Dispatch"; results/bench/sweep-h100-2026-12-14.json).
// Small M: 32-row CTAs (wr = 2) by default; 64-row CTAs (wr = 4) where the grid has rows to spare
// (wide N) or K is long (fewer activation re-reads per weight byte, split-K fills the machine).
// INT4 rows are half as long, so INT4 takes the wide CTAs from a smaller N than INT8.
// wbits: 4, 8, or 16 for the weight-only W4A16 GEMV.
fqk::SkinnyCfg skinny_auto(int64_t M, int64_t N, int64_t K, int sms, int wbits) {
  const bool w4a16 = wbits == 16;
  fqk::SkinnyCfg c{};
  if (w4a16 && M <= 8) c.nt = 1;
  else if (M <= 16) c.nt = 2;
  else if (M <= 32) c.nt = 4;
  // 48-token groups where they hold the batch (W4A4/W8A8; the W4A16 GEMV has no such instance):
  // at 41 tokens on the H200 they beat the 64-token groups in all 128 (kind, wr, split) pairs
  // swept, by 1-40%, median 13% (results/bench/sweep-m41-h200-2026-12-19.json): 7 of 48 token
  // rows are padding instead of 23 of 64, and a third ring stage fits the two-CTA budget
  else if (M <= 48 && !w4a16) c.nt = 6;
  else c.nt = 8;
  if (w4a16) c.wr = c.nt <= 2 ? 1 : (c.nt == 4 ? 2 : 4);
  else if (wbits == 4) c.wr = (N >= 4608 && c.nt <= 4) || (K >= 6144 && c.nt == 2) || K >= 16384 ? 4 : 2;
  else c.wr = (N >= 8192 && c.nt <= 4) || K >= 16384 ? 4 : 2;
  c.stages = 0;
  const int64_t bm = 16 * c.wr, ks = 8 / c.wr;
  const int64_t tiles = ((N + bm - 1) / bm) * ((M + c.nt * 8 - 1) / (c.nt * 8));
  const int64_t kc = (K + 127) / 128;
  int64_t split = 1;
  if (K >= 4096 || (c.nt >= 6 && tiles < 96)) {
    split = (2 * static_cast<int64_t>(sms)) / std::max<int64_t>(tiles, 1);
    split = std::min<int64_t>({split, K >= 16384 ? 8 : 4, std::max<int64_t>(kc / ks, 1)});
  }
  c.split = static_cast<int>(std::max<int64_t>(split, 1));
  return c;
}

// The wgmma tile: one 64 x 64 warpgroup tile at M <= 64; above, the fewest tile-waves weighted
// by a per-tile efficiency measured on the H100 (INT4 favours two consumer warpgroups along M,
// which share the unpacked weight tile), or split-K where the output is too small for the machine.
fqk::WgmmaCfg wgmma_auto(int64_t M, int64_t N, int64_t K, int sms, int wbits) {
  if (M <= 64) {
    // One 64 x 64 tile per CTA, unsplit. Split-K across CTAs (linear_cfg's p3) exists for
    // narrow outputs; the 41-token sweep on the H200 did not bear out a rule (docs/kernels.md).
    return {1, 1, 64};
  }
  // Split-K over 64 x 128 tiles where they fill at most half a wave and K is long enough that each
  // CTA keeps two or more 128-channel chunks, the split being the CTAs per tile that fit one wave
  // (at most 4). From the H200 sweeps at 167, 256, 712 and 1024 tokens of 2026-12-20
  // (results/bench/sweep-main-h200-2026-12-20.json, sweep-m167-...): INT4 6144 x 2048 at 256 tokens
  // 27.7 -> 18.1 us (split 2), pi0.5's 4096 x 1024 18.7 -> 10.8 us (split 4), 16384 x 2048 68.1 ->
  // 38.9 us; INT8 gains from K = 4096 only (its 2048 x 2048 goes 6.6 -> 8.0 us split) and less
  // (12.8 -> 11.3 us); at a wave or more of tiles (N = 4096 at 256 tokens) every split was slower.
  const int64_t tiles64 = ((M + 63) / 64) * ((N + 127) / 128);
  const int64_t kc = (K + 127) / 128;
  if (2 * tiles64 <= sms && K >= (wbits == 4 ? 2048 : 4096)) {
    const int64_t split = std::min<int64_t>({sms / std::max<int64_t>(tiles64, 1), 4, kc / 2});
    if (split >= 2) {
      fqk::WgmmaCfg c{1, 2, 64};
      c.split = static_cast<int>(split);
      return c;
    }
  }
  struct Cand { int wgm, wgn, bn, per_sm; double eff8, eff4; };
  const Cand cands[] = {{2, 1, 256, 1, 1.0, 1.0}, {1, 2, 128, 1, 0.95, 0.4}, {2, 1, 128, 1, 0.85, 0.8},
                        {1, 2, 64, 1, 0.8, 0.4},   {1, 1, 128, 1, 0.65, 0.4}, {1, 1, 64, 2, 0.55, 0.45}};
  double best = 1e300;
  fqk::WgmmaCfg pick{2, 1, 256};
  for (const Cand& c : cands) {
    const int64_t bmt = 64 * c.wgm, bnt = static_cast<int64_t>(c.bn) * c.wgn;
    const int64_t tiles = ((M + bmt - 1) / bmt) * ((N + bnt - 1) / bnt);
    const int64_t slots = static_cast<int64_t>(sms) * c.per_sm;
    const int64_t waves = (tiles + slots - 1) / slots;
    const double eff = wbits == 4 ? c.eff4 : c.eff8;
    const double cost = static_cast<double>(waves * c.per_sm) * static_cast<double>(bmt * bnt) / eff;
    if (cost < best * 0.999) { best = cost; pick = {c.wgm, c.wgn, c.bn}; }
  }
  return pick;
}

// Kind 10, the INT4 weights as wgmma's register operand, in the automatic choice (sm_90): above
// 32 tokens always; at 32 tokens or fewer for outputs of 8192 or more and K of 16384 or more, where
// the H200 sweeps of 2026-12-21 found it ahead of both small-M kernels' and kind 3's automatic
// choices (results/bench/sweep-main-h200-2026-12-21.json at 16 and 64 tokens, sweep-m41-/sweep-m50-:
// 14 shapes, 0.67-0.95x their time, geometric mean 0.87x). Narrower outputs at short K then stayed
// faster on the small-M kernels at 41 and 50 tokens (by up to 1.36x); after the register-A kernel's
// two-stage batches and staged epilogue (sessions 25-26) the H100 sweeps of 2026-12-22 at those
// token counts found kind 10 with one consumer warpgroup faster at all eight INT4 shapes, narrow
// ones included (wgmma_ra_auto).
bool auto_takes_ra(int64_t M, int64_t N, int64_t K) {
  return M > 32 || N >= 8192 || K >= 16384;
}

// Kind 10's tile: two consumer warpgroups (128 weight rows) per CTA, but one (64 rows) at 33-64
// tokens where the 64-row tiles make at most one wave (the H100 sweeps of 2026-12-22 at 41 and 50
// tokens, sweep-m41/-m50-h100-2026-12-22.json: the fastest configuration at all eight INT4 shapes,
// 5-25% before two warpgroups and 8-30% before the small-M kernel, with the split-K below); at 64
// tokens or fewer one token tile of 16, 32, 48 or 64 that holds the batch; above, the token tile
// (64, 128 or 256, at most 63 token rows past the batch, as the sweeps time them) of the fewest
// tile-waves weighted by a per-tile efficiency; split-K where the tiles fill at most half a wave
// and K >= 2048, the split min(SMs / tiles, 4, chunks / 2) (8 for K >= 16384 at 64 tokens or
// fewer). Fitted on the H200
// sweep of 2026-12-21 (sweep-main-h200-2026-12-21.json, 22 shapes at 256 and 1024 tokens; checked
// on sweep-m167/-m712 of the same day, 9 shapes): two warpgroups were the fastest kind-10 tile at
// every shape; above 64 tokens the rule's pick took 0.90x the time of the kind-3 choice below
// (geometric mean of 31; 0.73x at pi0.5's 16384 x 2048; slower at 2048 x 4096 and 1024 x 8192 at
// 1024 tokens, 1.06x and 1.12x, where kind 3's 128 x 256 tile wins, 2048 x 12288 at 167, 1.05x,
// 2048 x 49152 at 167 and 4096 x 1024 at 256, 1.01x).
fqk::WgmmaCfg wgmma_ra_auto(int64_t M, int64_t N, int64_t K, int sms) {
  const int wgn = (M > 32 && M <= 64 && (N + 63) / 64 <= sms) ? 1 : 2;
  const int64_t rows = (N + 64 * wgn - 1) / (64 * wgn);
  int bt = 64;
  int64_t tiles = 0;
  if (M <= 64) {
    bt = M <= 16 ? 16 : (M <= 32 ? 32 : (M <= 48 ? 48 : 64));
    tiles = rows;
  } else {
    struct Cand { int bt; double eff; };
    const Cand cands[] = {{64, 0.75}, {128, 1.0}, {256, 1.08}};
    double best = 1e300;
    for (const Cand& c : cands) {
      if (c.bt >= M + 64) continue;  // a whole idle 64-token block (never timed by the sweeps)
      const int64_t t = ((M + c.bt - 1) / c.bt) * rows;
      const double cost = static_cast<double>((t + sms - 1) / sms) * c.bt / c.eff;
      if (cost < best * 0.999) { best = cost; bt = c.bt; tiles = t; }
    }
  }
  fqk::WgmmaCfg c{1, wgn, bt};
  c.ra = true;
  const int64_t kc = (K + 127) / 128;
  if (2 * tiles <= sms && K >= 2048) {
    const int64_t cap = M <= 64 && K >= 16384 ? 8 : 4;
    const int64_t split = std::min<int64_t>({sms / std::max<int64_t>(tiles, 1), cap, kc / 2});
    if (split >= 2) c.split = static_cast<int>(split);
  }
  return c;
}

// Kind 0: the wgmma kernel above 64 tokens, and from 33 tokens where it wins on the H100: wide
// N, or INT8 weights short enough in K (on sm_90 INT4 from 33 tokens takes kind 10 before this).
bool auto_takes_wgmma(int64_t M, int64_t N, int64_t K, int wbits) {
  return M > 64 || (M > 32 && (N > 4096 || (wbits == 8 && K < 12288)));
}

// The heuristic's choice (kind 0 where the dispatch table has no entry), as data: kind 1 (2 with
// the native s4 MMA, sm_80-89) with `sk`, or kind 3 / 10 with `wg`. K is the padded K.
struct AutoChoice { int kind = 1; fqk::SkinnyCfg sk{}; fqk::WgmmaCfg wg{1, 1, 64}; };
AutoChoice auto_choice(int64_t M, int64_t N, int64_t K, int wbits, int sms, bool wgmma, bool native_s4) {
  AutoChoice a;
  if (wgmma && wbits == 4 && auto_takes_ra(M, N, K)) {
    a.kind = 10;
    a.wg = wgmma_ra_auto(M, N, K, sms);
  } else if (wgmma && auto_takes_wgmma(M, N, K, wbits)) {
    a.kind = 3;
    a.wg = wgmma_auto(M, N, K, sms, wbits);
  } else {
    a.kind = native_s4 ? 2 : 1;
    a.sk = skinny_auto(M, N, K, sms, wbits);
  }
  return a;
}

// The measured dispatch table (fq/kernel_tuning/*.json, installed by fq/kernels.py at load):
// for an exact (device name, weight bits, M, K, N) the configuration a sweep found fastest on that
// device; kind 0 takes it before the heuristics above. Rows: bits, M, K, N, kind, p0, p1, p2, p3.
// bits 16 is the W4A16 GEMV (fq::w4a16_linear): kind 1 or 9 (lean), p = (nt, wr, split).
using TunedKey = std::tuple<std::string, int64_t, int64_t, int64_t, int64_t>;
using TunedCfg = std::array<int64_t, 5>;
std::mutex g_tuned_mu;
std::map<TunedKey, TunedCfg>& tuned_table() {
  static std::map<TunedKey, TunedCfg> t;
  return t;
}

// The fast paths need K % 32 == 0 (16-byte rows): linear_impl pads K with zero codes to this.
int64_t padded_k(int64_t K) { return (K + 31) / 32 * 32; }

// The resident-activation kernels' configuration (kinds 5, 6, 8): 32-row CTAs unless p1 says,
// kind 8 with the ring twice as deep, p2 CTAs (0: one wave); p0/p1 = 0 keep base's nt/wr.
fqk::SkinnyCfg resident_cfg(fqk::SkinnyCfg c, int64_t kind, int64_t p0, int64_t p1, int64_t p2) {
  c.wr = 2;
  c.stages = kind == 8 ? 1 : 0;
  if (p0 > 0) c.nt = static_cast<int>(p0);
  else if (c.nt == 6) c.nt = 8;  // the resident kernel has no 48-token groups
  if (p1 > 0) c.wr = static_cast<int>(p1);
  c.split = static_cast<int>(p2);
  return c;
}

// What a wgmma kind (3, 4, 7, 10, 11) says of its configuration beside the tile: 4 clusters of two
// CTAs, 7 unpacker warps, 10 and 11 the register-A kernel (11 its persistent form); p3 the split
// (0: none). One place for the table's row check and for linear_impl.
void set_wgmma_kind(fqk::WgmmaCfg& c, int64_t kind, int64_t p3) {
  c.cm = kind == 4 ? 2 : 1;
  c.unpackers = kind == 7;
  c.ra = kind == 10 || kind == 11;
  c.persist = kind == 11;
  c.split = p3 > 0 ? static_cast<int>(p3) : 1;
}

// Why a table row (bits, M, K, N, kind, p0, p1, p2, p3) names no launchable configuration, or "":
// the instance must exist (the launchers' own lists), and a split only where the kind takes one.
std::string tuned_row_problem(const int64_t* r) {
  const int64_t bits = r[0], K = r[2], kind = r[4], p0 = r[5], p1 = r[6], p2 = r[7], p3 = r[8];
  const int64_t chunks = (K + 127) / 128;
  const auto small = [](int64_t v) { return v >= 0 && v <= 1024; };
  if (!small(p0) || !small(p1) || !small(p2) || !small(p3)) return "p and split must be in [0, 1024]";
  if (kind == 1 || kind == 2 || kind == 9) {  // small-M kernel (bits 16: W4A16): p = nt, wr, split
    if (p3 != 0) return "a split of the wgmma kind only (the small-M kernel's split is p[2])";
    if (p0 < 1 || p1 < 1) return "the small-M kernel needs an explicit nt and wr";
    if (!fqk::skinny_has_instance(static_cast<int>(bits), static_cast<int>(p0), static_cast<int>(p1), kind == 9))
      return "no such (nt, wr) instance of the small-M kernel";
    if (p2 > chunks) return "p[2], the split, exceeds the 128-channel chunks of K";
    return "";
  }
  if (kind == 5 || kind == 6 || kind == 8) {  // resident activations: p = nt, wr, CTAs
    if (p3 != 0) return "a split of the wgmma kind only";
    if (!fqk::skinny_resident_has_instance(static_cast<int>(p0), static_cast<int>(p1)))
      return "no such (nt, wr) instance of the resident kernel";
    // M and K are exact in a row: the tokens and the padded K must fit its shared memory, as
    // linear_impl checks before each launch (else every call at this shape would fail)
    const fqk::SkinnyCfg c = resident_cfg(fqk::SkinnyCfg{}, kind, p0, p1, p2);
    const int64_t Kp = padded_k(K);
    if (r[1] > 8 * p0 || Kp > (1 << 20) ||
        !fqk::skinny_resident_fits(static_cast<int>(r[1]), static_cast<int>(Kp), static_cast<int>(bits), c))
      return "the resident kernel cannot hold M tokens (at most 8 nt) and K's codes in shared memory";
    return "";
  }
  // kinds 3, 4, 7, 10, 11: wgmma, p = wgm, wgn, bn (kinds 10 and 11: 1, wgn, tokens); p3 the split
  if ((kind == 10 || kind == 11) && bits != 4) return "kinds 10 and 11 (register-A wgmma) take INT4 weights only";
  if (kind == 11 && p3 > 1) return "kind 11 (the persistent register-A wgmma) takes no split";
  fqk::WgmmaCfg c{static_cast<int>(p0), static_cast<int>(p1), static_cast<int>(p2)};
  set_wgmma_kind(c, kind, p3);
  if (!fqk::wgmma_has_instance(c)) return "no such wgmma tile (or split-K with a cluster)";
  if (c.split > chunks) return "the split exceeds the 128-channel chunks of K";
  return "";
}

// An explicit small-M / W4A16 configuration (wbits 4, 8, or 16) must name a template instance.
void check_skinny_instance(const char* name, int wbits, const fqk::SkinnyCfg& c, int64_t M, int64_t K, int64_t N) {
  TORCH_CHECK(fqk::skinny_has_instance(wbits, c.nt, c.wr, c.lean != 0), name, ": no ", c.lean ? "lean " : "",
              "instance (nt, wr) = (", c.nt, ", ", c.wr, ") of the ", wbits == 16 ? "W4A16" : "small-M",
              " kernel (M=", M, ", K=", K, ", N=", N, "; docs/kernels.md lists them)");
}

// Replace the table's entries for one device name; returns how many it now holds for it.
int64_t set_tuning(std::string device, at::IntArrayRef rows) {
  TORCH_CHECK(rows.size() % 9 == 0, "fq::set_tuning: rows must hold 9 integers each, got ", rows.size());
  for (size_t i = 0; i < rows.size(); i += 9) {  // every row first: a bad one leaves the table as it was
    const int64_t* r = &rows[i];
    TORCH_CHECK(r[0] == 4 || r[0] == 8 || r[0] == 16, "fq::set_tuning: row ", i / 9,
                ": bits must be 4, 8 or 16 (W4A16), got ", r[0]);
    TORCH_CHECK(r[0] != 16 || r[4] == 1 || r[4] == 9, "fq::set_tuning: row ", i / 9,
                ": a W4A16 entry takes kind 1 or 9, got ", r[4]);
    TORCH_CHECK(r[1] > 0 && r[2] > 0 && r[3] > 0, "fq::set_tuning: row ", i / 9, ": M, K, N must be positive");
    TORCH_CHECK(r[4] >= 1 && r[4] <= 11, "fq::set_tuning: row ", i / 9, ": unknown kernel kind ", r[4]);
    const std::string bad = tuned_row_problem(r);
    TORCH_CHECK(bad.empty(), "fq::set_tuning: row ", i / 9, " (bits ", r[0], ", M ", r[1], ", K ", r[2], ", N ", r[3],
                ", kind ", r[4], ", p ", r[5], " ", r[6], " ", r[7], ", split ", r[8], "): ", bad);
  }
  std::lock_guard<std::mutex> lock(g_tuned_mu);
  auto& t = tuned_table();
  for (auto it = t.begin(); it != t.end();) it = std::get<0>(it->first) == device ? t.erase(it) : std::next(it);
  for (size_t i = 0; i < rows.size(); i += 9) {
    const int64_t* r = &rows[i];
    t[TunedKey{device, r[0], r[1], r[2], r[3]}] = TunedCfg{r[4], r[5], r[6], r[7], r[8]};
  }
  int64_t n = 0;
  for (const auto& kv : t) n += std::get<0>(kv.first) == device;
  return n;
}

bool tuned_config(const Tensor& t, int64_t bits, int64_t M, int64_t K, int64_t N, TunedCfg* out) {
  std::lock_guard<std::mutex> lock(g_tuned_mu);
  const auto& tab = tuned_table();
  if (tab.empty()) return false;
  const auto it = tab.find(TunedKey{at::cuda::getDeviceProperties(t.get_device())->name, bits, M, K, N});
  if (it == tab.end()) return false;
  *out = it->second;
  return true;
}

// Ticket counters of the split-K fix-up: one int per output tile, zero between launches (the
// last CTA of a tile resets its counter), and after them the fused prologue's three counters
// (fqk::FusedPrologue::sync, reset by its last CTA). Allocated once per device, outside graph capture.
constexpr size_t kMaxTickets = 1 << 16;
constexpr size_t kCounterWords = kMaxTickets + 32;
int* ticket_counters(int dev) {
  static std::mutex mu;
  static int* ptr[64] = {};
  std::lock_guard<std::mutex> lock(mu);
  if (dev < 0 || dev >= 64) return nullptr;
  if (ptr[dev] != nullptr) return ptr[dev];
  cudaStreamCaptureStatus st = cudaStreamCaptureStatusNone;
  if (cudaStreamIsCapturing(at::cuda::getCurrentCUDAStream(), &st) != cudaSuccess ||
      st != cudaStreamCaptureStatusNone) {
    cudaGetLastError();
    // first use inside a capture: run without split-K. Integer outputs are the same bits; a
    // W4A16 output can differ by float rounding of the sum, so say it (once).
    TORCH_WARN_ONCE("fq kernels: the first split-K launch on device ", dev, " came inside a CUDA graph capture; "
                    "the captured GEMMs run unsplit (run one call eagerly before capturing to keep split-K)");
    return nullptr;
  }
  int* p = nullptr;
  if (cudaMalloc(&p, kCounterWords * sizeof(int)) != cudaSuccess || cudaMemset(p, 0, kCounterWords * sizeof(int)) != cudaSuccess) {
    cudaGetLastError();
    if (p) cudaFree(p);
    return nullptr;
  }
  cudaDeviceSynchronize();
  ptr[dev] = p;
  return p;
}

// Launch a kernel configuration `c` (small-M or wgmma) with its split-K workspace: `tiles(c)`
// ticket counters and `words(c)` int32 of partials. Falls back to split = 1 when the ticket
// counters are unavailable (first use inside a graph capture) or too few.
template <typename Cfg, typename Tiles, typename Words, typename Launch>
void run_split_k(const Tensor& like, Cfg c, Tiles&& tiles, Words&& words, Launch&& launch, const char* name) {
  Tensor ws;
  int* ctr = nullptr;
  if (c.split > 1) {
    ctr = ticket_counters(like.get_device());
    if (ctr == nullptr || tiles(c) > kMaxTickets) {
      c.split = 1;
      ctr = nullptr;
    } else {
      ws = at::empty({static_cast<int64_t>(words(c))}, like.options().dtype(at::kInt));
    }
  }
  check_cuda(launch(c, ws.defined() ? ws.data_ptr<int>() : nullptr, ctr), name);
}

template <typename Launch>
void run_skinny(const Tensor& like, int M, int N, fqk::SkinnyCfg c, Launch&& launch, const char* name) {
  run_split_k(like, c, [&](fqk::SkinnyCfg cc) { return fqk::skinny_tiles(M, N, cc); },
              [&](fqk::SkinnyCfg cc) { return fqk::skinny_workspace_words(M, N, cc); }, launch, name);
}

// A GEMM's weight operands, checked against K and moved to the activations' device: the weight
// codes contiguous (int4 packed [N, K/2] or int8 [N, K]), w_scale and bias (optional) float32 [N].
struct GemmIn {
  Tensor w, w_scale, bias;
};
GemmIn gemm_in(const Tensor& w_in, const Tensor& w_scale_in, const c10::optional<Tensor>& bias_in, at::Device dev,
               int64_t wbits, int64_t K, const char* name) {
  TORCH_CHECK(w_in.dim() == 2, name, ": weight must be 2-D");
  const int64_t N = w_in.size(0);
  if (wbits == 4) {
    TORCH_CHECK(w_in.scalar_type() == at::kByte, name, ": packed weight must be uint8 [N, K/2]");
    TORCH_CHECK(K % 2 == 0 && w_in.size(1) * 2 == K, name, ": packed weight has ", w_in.size(1), " bytes per row, K=", K);
  } else {
    TORCH_CHECK(w_in.scalar_type() == at::kChar && w_in.size(1) == K, name, ": weight must be int8 [N, K]");
  }
  TORCH_CHECK(w_scale_in.numel() == N && w_scale_in.scalar_type() == at::kFloat, name, ": w_scale must be float32 [N]");
  GemmIn op;
  op.w = w_in.to(dev).contiguous();
  op.w_scale = w_scale_in.to(dev).contiguous().reshape({N});
  if (bias_in.has_value() && bias_in->defined()) {
    op.bias = bias_in->to(dev, at::kFloat).contiguous().reshape({-1});
    TORCH_CHECK(op.bias.numel() == N, name, ": bias has ", op.bias.numel(), " entries, expected ", N);
  }
  return op;
}

// A wgmma kind's configuration from a table row's or linear_cfg's parameters (0: the default):
// kinds 10 / 11 start from the widest register-A tile (2 warpgroups x 64 rows, 128 tokens), the
// others from the heuristic; an explicit tile runs unsplit unless p3 says.
fqk::WgmmaCfg explicit_wgmma_cfg(int64_t kind, int64_t p0, int64_t p1, int64_t p2, int64_t p3, int64_t M, int64_t N,
                                 int64_t Kp, int sms, int wbits) {
  const bool ra = kind == 10 || kind == 11;
  fqk::WgmmaCfg c = ra ? fqk::WgmmaCfg{1, 2, 128} : wgmma_auto(M, N, Kp, sms, wbits);
  if (p0 > 0) c.wgm = static_cast<int>(p0);
  if (p1 > 0) c.wgn = static_cast<int>(p1);
  if (p2 > 0) c.bn = static_cast<int>(p2);
  set_wgmma_kind(c, kind, p3);
  return c;
}

Tensor linear_impl(const Tensor& codes_in, const Tensor& delta_in, const Tensor& w_in, const Tensor& w_scale_in,
                   const c10::optional<Tensor>& bias_in, c10::optional<at::ScalarType> out_dtype, int64_t wbits,
                   int64_t kind, int64_t p0, int64_t p1, int64_t p2, int64_t p3) {
  const char* name = wbits == 4 ? "fq::w4a4_linear" : "fq::w8a8_linear";
  TORCH_CHECK(wbits == 4 || wbits == 8, "fq linear: wbits must be 4 or 8");
  TORCH_CHECK(codes_in.is_cuda() && codes_in.dim() == 2 && codes_in.scalar_type() == at::kChar, name,
              ": codes must be a 2-D int8 CUDA tensor [M, K]");
  const int64_t M = codes_in.size(0), K = codes_in.size(1);
  TORCH_CHECK(delta_in.numel() == M && delta_in.scalar_type() == at::kFloat, name, ": delta must be float32 [M]");
  TORCH_CHECK(K > 0, name, ": K must be positive");
  c10::cuda::CUDAGuard guard(codes_in.device());
  Tensor codes = codes_in.contiguous();
  GemmIn op = gemm_in(w_in, w_scale_in, bias_in, codes.device(), wbits, K, name);
  Tensor w = op.w;
  const int64_t N = w.size(0);
  const Tensor delta = delta_in.to(codes.device()).contiguous().reshape({M});
  const Tensor& w_scale = op.w_scale;
  const Tensor& bias = op.bias;
  const at::ScalarType odt = out_dtype.has_value() ? *out_dtype : at::kBFloat16;
  Tensor out = at::empty({M, N}, codes.options().dtype(odt));
  if (M == 0 || N == 0) return out;
  TunedCfg tc{};
  if (kind == 0 && tuned_config(codes, wbits, M, K, N, &tc)) {
    kind = tc[0]; p0 = tc[1]; p1 = tc[2]; p2 = tc[3]; p3 = tc[4];
  }
  // Fast paths need K % 32 == 0 (16-byte rows); pad with zero codes otherwise (exact, slower).
  const int64_t Kp = padded_k(K);
  if (Kp != K) {
    codes = at::constant_pad_nd(codes, {0, Kp - K}, 0);
    w = at::constant_pad_nd(w, {0, (Kp - K) * wbits / 8}, 0);
  }
  // cp.async and TMA read 16-byte pieces: a contiguous view at an odd storage offset is copied
  if (!aligned(codes.data_ptr(), 16)) codes = codes.clone();
  if (!aligned(w.data_ptr(), 16)) w = w.clone();
  fqk::GemmArgs g{};
  g.a = codes.data_ptr<int8_t>();
  g.delta = delta.data_ptr<float>();
  g.w = w.data_ptr();
  g.w_scale = w_scale.data_ptr<float>();
  g.bias = bias.defined() ? bias.data_ptr<float>() : nullptr;
  g.out = out.data_ptr();
  g.out_dtype = out_code(odt);
  g.M = static_cast<int>(M);
  g.N = static_cast<int>(N);
  g.K = static_cast<int>(Kp);
  const int cc = device_cc(codes);
  TORCH_CHECK(cc >= 80, name, ": needs compute capability >= 8.0, device has ", cc / 10, ".", cc % 10);
  const int sms = device_sms(codes);
  const bool pdl = use_pdl(codes);
  auto stream = at::cuda::getCurrentCUDAStream();
  const bool native_s4 = wbits == 4 && cc < 90;
  const int wb = static_cast<int>(wbits);
  auto skinny = [&](fqk::SkinnyCfg c, bool s4) {
    run_skinny(codes, g.M, g.N, c, [&](fqk::SkinnyCfg cc, int* ws, int* ctr) {
      return fqk::launch_skinny(g, wb, s4, cc, ws, ctr, stream, pdl);
    }, name);
  };
  auto wgmma = [&](fqk::WgmmaCfg c) {
    run_split_k(codes, c, [&](fqk::WgmmaCfg cc) { return fqk::wgmma_tiles(g.M, g.N, cc); },
                [&](fqk::WgmmaCfg cc) { return fqk::wgmma_workspace_words(g.M, g.N, cc); },
                [&](fqk::WgmmaCfg cc, int* ws, int* ctr) { return fqk::launch_wgmma(g, wb, cc, ws, ctr, stream, pdl); },
                name);
  };
  if (kind == 0) {
    const AutoChoice a = auto_choice(M, N, Kp, wb, sms, wgmma_ok(codes), native_s4);
    if (a.kind == 3 || a.kind == 10) wgmma(a.wg);
    else skinny(a.sk, a.kind == 2);
  } else if (kind == 1 || kind == 2 || kind == 9) {
    fqk::SkinnyCfg c = skinny_auto(M, N, Kp, sms, wb);
    if (p0 > 0) c.nt = static_cast<int>(p0);
    if (p1 > 0) c.wr = static_cast<int>(p1);
    if (p2 > 0) c.split = static_cast<int>(p2);
    c.lean = kind == 9 ? 1 : 0;  // INT4 through the s8 MMA on every architecture
    check_skinny_instance(name, wb, c, M, K, N);
    skinny(c, kind == 2 && wbits == 4);
  } else if (kind == 5 || kind == 6 || kind == 8) {
    const fqk::SkinnyCfg c = resident_cfg(skinny_auto(M, N, Kp, sms, wb), kind, p0, p1, p2);
    TORCH_CHECK(fqk::skinny_resident_fits(g.M, g.K, wb, c), name, ": the resident-activation kernel takes M <= ",
                c.nt * 8, " and K with its codes in shared memory (M=", M, ", K=", Kp, ", nt=", c.nt, ", wr=", c.wr, ")");
    check_cuda(fqk::launch_skinny_resident(g, wb, native_s4 || (kind == 6 && wbits == 4), c, stream, pdl), name);
  } else if (kind == 3 || kind == 4 || kind == 7 || kind == 10 || kind == 11) {
    TORCH_CHECK(wgmma_ok(codes), name, ": the wgmma kernel needs an sm_90 device and an sm_90 build");
    TORCH_CHECK((kind != 10 && kind != 11) || wbits == 4, name, ": kind ", kind,
                " (register-A wgmma) takes INT4 weights only");
    TORCH_CHECK(kind != 11 || p3 <= 1, name, ": kind 11 (the persistent register-A wgmma) takes no split (p3=", p3, ")");
    fqk::WgmmaCfg c = explicit_wgmma_cfg(kind, p0, p1, p2, p3, M, N, Kp, sms, wb);
    TORCH_CHECK(c.split <= (Kp + 127) / 128 && (c.split == 1 || c.cm == 1), name,
                ": wgmma split-K takes at most one CTA per 128-channel chunk and no cluster (split=", c.split,
                ", K=", Kp, ", kind=", kind, ")");
    TORCH_CHECK(fqk::wgmma_has_instance(c), name, ": no wgmma instance (wgm, wgn, bn) = (", c.wgm, ", ", c.wgn,
                ", ", c.bn, ") for kind ", kind, " (docs/kernels.md lists them)");
    wgmma(c);
  } else {
    TORCH_CHECK(false, name, ": unknown kernel kind ", kind);
  }
  return out;
}

Tensor w4a4_linear(const Tensor& codes, const Tensor& delta, const Tensor& w, const Tensor& w_scale,
                   const c10::optional<Tensor>& bias, c10::optional<at::ScalarType> out_dtype) {
  return linear_impl(codes, delta, w, w_scale, bias, out_dtype, 4, 0, 0, 0, 0, 0);
}
Tensor w8a8_linear(const Tensor& codes, const Tensor& delta, const Tensor& w, const Tensor& w_scale,
                   const c10::optional<Tensor>& bias, c10::optional<at::ScalarType> out_dtype) {
  return linear_impl(codes, delta, w, w_scale, bias, out_dtype, 8, 0, 0, 0, 0, 0);
}
Tensor linear_cfg(const Tensor& codes, const Tensor& delta, const Tensor& w, const Tensor& w_scale,
                  const c10::optional<Tensor>& bias, int64_t wbits, int64_t kind, int64_t p0, int64_t p1, int64_t p2,
                  c10::optional<at::ScalarType> out_dtype, int64_t p3) {
  return linear_impl(codes, delta, w, w_scale, bias, out_dtype, wbits, kind, p0, p1, p2, p3);
}

// ---------------------------------------------------------------------------------------------
// A site's prologue then its one W{bits}A{bits} GEMM (eq. quant, eq. integer). fuse 0 (the default):
// fq::prologue then the GEMM, two launches. fuse 1: one launch where the register-A kernel's fused
// form (fqk::launch_wgmma_fused) holds the configuration fq::w4a4_linear would run (kind 10 by the
// dispatch table or the automatic choice; bf16 x, 1-64 tokens, K % 32 == 0, at most 64 channels a
// consumer thread), else the two. The same bits either way. The fused form was measured slower
// than the two launches under programmatic dependent launch (H100 and H200, 2026-12-25,
// docs/kernels.md): its hand-off through global counters costs more than the kernel boundary.
// The kind-10 configuration fq::w4a4_linear launches for (M, K, N), or false where it runs another kind.
bool ra_choice(const Tensor& t, int64_t M, int64_t K, int64_t N, int sms, fqk::WgmmaCfg* out) {
  TunedCfg tc{};
  if (tuned_config(t, 4, M, K, N, &tc)) {
    if (tc[0] != 10) return false;
    *out = explicit_wgmma_cfg(10, tc[1], tc[2], tc[3], tc[4], M, N, K, sms, 4);
    return true;
  }
  const AutoChoice a = auto_choice(M, N, K, 4, sms, true, false);
  if (a.kind != 10) return false;
  *out = a.wg;
  return true;
}

// fq::quant_linear's plan for (M, K, N): the configuration in *c and the CTAs that quantize rows,
// or 0 where it runs two launches (x_ok: bf16 rows in 16-byte pieces; the counters must exist).
int64_t fused_plan(const Tensor& like, int64_t bits, int64_t M, int64_t K, int64_t N, int64_t fuse, bool x_ok,
                   fqk::WgmmaCfg* c) {
  const int sms = device_sms(like);
  if (fuse <= 0 || bits != 4 || !x_ok || M <= 0 || N <= 0 || K % 32 != 0 || !wgmma_ok(like) ||
      !ra_choice(like, M, K, N, sms, c) || !fqk::wgmma_fused_fits(*c, static_cast<int>(M), static_cast<int>(K)) ||
      ticket_counters(like.get_device()) == nullptr)
    return 0;
  if (c->split > 1 && fqk::wgmma_tiles(M, N, *c) > kMaxTickets) c->split = 1;  // as run_split_k would
  return std::min<int64_t>({static_cast<int64_t>(fqk::wgmma_grid_ctas(M, N, *c)), sms, M});
}

Tensor quant_linear(const Tensor& x_in, const c10::optional<Tensor>& inv_scale, int64_t beta, int64_t bits,
                    double clip_ratio, const Tensor& w_in, const Tensor& w_scale_in, const c10::optional<Tensor>& bias_in,
                    c10::optional<at::ScalarType> out_dtype, int64_t fuse) {
  const char* name = "fq::quant_linear";
  TORCH_CHECK(fuse == 0 || fuse == 1, name, ": fuse must be 0 or 1, got ", fuse);
  PrologueIn p = prologue_in(x_in, inv_scale, beta, bits, clip_ratio, name);
  c10::cuda::CUDAGuard guard(x_in.device());
  const int64_t M = p.a.M, K = p.a.K;
  const GemmIn op = gemm_in(w_in, w_scale_in, bias_in, p.x.device(), bits, K, name);
  const int64_t N = op.w.size(0);
  fqk::WgmmaCfg c{1, 1, 64};
  const int64_t ctas = fused_plan(p.x, bits, M, K, N, fuse, p.a.x_dtype == fqk::IN_BF16 && p.a.vec_ok, &c);
  if (ctas == 0) {
    const auto [codes, delta] = run_prologue(p);
    return linear_impl(codes, delta, op.w, op.w_scale, op.bias, out_dtype, bits, 0, 0, 0, 0, 0);
  }
  Tensor w = aligned(op.w.data_ptr(), 16) ? op.w : op.w.clone();  // TMA reads 16-byte pieces
  Tensor codes = at::empty({M, K}, p.x.options().dtype(at::kChar));
  Tensor delta = at::empty({M}, p.x.options().dtype(at::kFloat));
  const at::ScalarType odt = out_dtype.has_value() ? *out_dtype : at::kBFloat16;
  Tensor out = at::empty({M, N}, p.x.options().dtype(odt));
  fqk::GemmArgs g{};
  g.a = codes.data_ptr<int8_t>();
  g.delta = delta.data_ptr<float>();
  g.w = w.data_ptr();
  g.w_scale = op.w_scale.data_ptr<float>();
  g.bias = op.bias.defined() ? op.bias.data_ptr<float>() : nullptr;
  g.out = out.data_ptr();
  g.out_dtype = out_code(odt);
  g.M = static_cast<int>(M);
  g.N = static_cast<int>(N);
  g.K = static_cast<int>(K);
  fqk::FusedPrologue fp{};
  fp.x = p.a.x;
  fp.inv_scale = p.a.inv_scale;
  fp.codes = codes.data_ptr<int8_t>();
  fp.delta = delta.data_ptr<float>();
  fp.beta = p.a.beta;
  fp.q = p.a.q;
  fp.clip = p.a.clip;
  fp.use_clip = p.a.use_clip;
  fp.norm = p.a.norm;
  fp.sync = ticket_counters(p.x.get_device()) + kMaxTickets;
  fp.ctas = static_cast<int>(ctas);
  const bool pdl = use_pdl(p.x);
  auto stream = at::cuda::getCurrentCUDAStream();
  run_split_k(codes, c, [&](fqk::WgmmaCfg cc) { return fqk::wgmma_tiles(g.M, g.N, cc); },
              [&](fqk::WgmmaCfg cc) { return fqk::wgmma_workspace_words(g.M, g.N, cc); },
              [&](fqk::WgmmaCfg cc, int* ws, int* ctr) { return fqk::launch_wgmma_fused(g, fp, cc, ws, ctr, stream, pdl); },
              name);
  return out;
}

// Whether fq::quant_linear would run (M, K, N) at `bits` as one fused launch on this tensor's device
// (with `fuse` as there), for the benchmark's records and the tests.
bool quant_linear_fuses(const Tensor& like, int64_t bits, int64_t M, int64_t K, int64_t N, int64_t fuse) {
  TORCH_CHECK(like.is_cuda(), "fq::quant_linear_fuses: takes a CUDA tensor for the device");
  fqk::WgmmaCfg c{1, 1, 64};
  return fused_plan(like, bits, M, K, N, fuse, true, &c) > 0;
}

// ---------------------------------------------------------------------------------------------
// nt, split, wr: 0 takes the heuristic's value; lean: the lean stage issue (like kind 9).
Tensor w4a16_impl(const Tensor& x_in, const Tensor& w_in, const Tensor& w_scale_in, const c10::optional<Tensor>& bias_in,
                  int64_t nt, int64_t split, int64_t wr, int64_t lean) {
  TORCH_CHECK(x_in.is_cuda() && x_in.dim() == 2, "fq::w4a16_linear: x must be a 2-D CUDA tensor [M, K]");
  TORCH_CHECK(x_in.scalar_type() == at::kBFloat16 || x_in.scalar_type() == at::kHalf,
              "fq::w4a16_linear: x must be bfloat16 or float16, got ", x_in.scalar_type());
  const int64_t M = x_in.size(0), K = x_in.size(1);
  TORCH_CHECK(w_in.dim() == 2 && w_in.scalar_type() == at::kByte && w_in.size(1) * 2 == K,
              "fq::w4a16_linear: packed weight must be uint8 [N, K/2]");
  const int64_t N = w_in.size(0);
  TORCH_CHECK(w_scale_in.numel() == N && w_scale_in.scalar_type() == at::kFloat,
              "fq::w4a16_linear: w_scale must be float32 [N]");
  c10::cuda::CUDAGuard guard(x_in.device());
  Tensor x = x_in.contiguous();
  Tensor w = w_in.to(x.device()).contiguous();
  const Tensor w_scale = w_scale_in.to(x.device()).contiguous().reshape({N});
  Tensor bias;
  if (bias_in.has_value() && bias_in->defined()) {
    bias = bias_in->to(x.device(), at::kFloat).contiguous().reshape({-1});
    TORCH_CHECK(bias.numel() == N, "fq::w4a16_linear: bias has ", bias.numel(), " entries, expected ", N);
  }
  Tensor out = at::empty({M, N}, x.options());
  if (M == 0 || N == 0) return out;
  const int64_t Kp = padded_k(K);
  if (Kp != K) {
    x = at::constant_pad_nd(x, {0, Kp - K}, 0);
    w = at::constant_pad_nd(w, {0, (Kp - K) / 2}, 0);
  }
  if (!aligned(x.data_ptr(), 16)) x = x.clone();  // as in the integer GEMMs
  if (!aligned(w.data_ptr(), 16)) w = w.clone();
  const int cc = device_cc(x);
  TORCH_CHECK(cc >= 80, "fq::w4a16_linear: needs compute capability >= 8.0");
  fqk::W4A16Args a{};
  a.x = x.data_ptr();
  a.x_dtype = x.scalar_type() == at::kBFloat16 ? fqk::IN_BF16 : fqk::IN_F16;
  a.w = w.data_ptr<uint8_t>();
  a.w_scale = w_scale.data_ptr<float>();
  a.bias = bias.defined() ? bias.data_ptr<float>() : nullptr;
  a.out = out.data_ptr();
  a.M = static_cast<int>(M);
  a.N = static_cast<int>(N);
  a.K = static_cast<int>(Kp);
  fqk::SkinnyCfg c = skinny_auto(M, N, Kp, device_sms(x), 16);
  TunedCfg tc{};
  if (nt == 0 && split == 0 && wr == 0 && lean == 0 && tuned_config(x, 16, M, K, N, &tc)) {
    lean = tc[0] == 9; nt = tc[1]; wr = tc[2]; split = tc[3];  // rows: kind, nt, wr, split
  }
  if (nt > 0) c.nt = static_cast<int>(nt);
  if (split > 0) c.split = static_cast<int>(split);
  if (wr > 0) c.wr = static_cast<int>(wr);
  c.lean = lean != 0 ? 1 : 0;
  // The lean instances stop at 16-token groups (the modulation GEMVs); above 16 tokens the
  // heuristic's wider group has none, so an unnamed group takes (2, 1) over several M tiles.
  if (c.lean && nt == 0 && c.nt > 2) {
    c.nt = 2;
    if (wr == 0) c.wr = 1;
  }
  check_skinny_instance("fq::w4a16", 16, c, M, K, N);
  auto stream = at::cuda::getCurrentCUDAStream();
  const bool pdl = use_pdl(x);
  run_skinny(x, a.M, a.N, c, [&](fqk::SkinnyCfg cc, int* ws, int* ctr) {
    return fqk::launch_w4a16(a, cc, ws, ctr, stream, pdl);
  }, "fq::w4a16_linear");
  return out;
}
Tensor w4a16_linear(const Tensor& x, const Tensor& w, const Tensor& w_scale, const c10::optional<Tensor>& bias) {
  return w4a16_impl(x, w, w_scale, bias, 0, 0, 0, 0);
}
Tensor w4a16_cfg(const Tensor& x, const Tensor& w, const Tensor& w_scale, const c10::optional<Tensor>& bias, int64_t nt,
                 int64_t split, int64_t wr, int64_t lean) {
  return w4a16_impl(x, w, w_scale, bias, nt, split, wr, lean);
}

// fq::heuristic_config: what kind 0 takes where the dispatch table has no entry, without a device
// (the SM count and whether wgmma runs are given): [kind, p0, p1, p2, split] as linear_cfg names a
// configuration (small-M kinds 1/2: nt, wr, split, 0; wgmma kinds 3/10: wgm or 1, wgn, bn or tokens,
// split or 0). For tests and tools on machines without a GPU.
std::vector<int64_t> heuristic_config(int64_t wbits, int64_t M, int64_t K, int64_t N, int64_t sms, bool wgmma,
                                      bool native_s4) {
  TORCH_CHECK(wbits == 4 || wbits == 8, "fq::heuristic_config: wbits must be 4 or 8, got ", wbits);
  TORCH_CHECK(M > 0 && K > 0 && N > 0 && sms > 0, "fq::heuristic_config: M, K, N and sms must be positive");
  const AutoChoice a = auto_choice(M, N, padded_k(K), static_cast<int>(wbits), static_cast<int>(sms), wgmma,
                                   native_s4 && wbits == 4);
  if (a.kind == 3 || a.kind == 10)
    return {a.kind, a.wg.wgm, a.wg.wgn, a.wg.bn, a.wg.split > 1 ? a.wg.split : 0};
  return {a.kind, a.sk.nt, a.sk.wr, a.sk.split, 0};
}

std::string build_info() {
  const bool wg = fqk::wgmma_compiled();
  return std::string("archs=") + FQ_BUILD_ARCHS + ";wgmma=" + (wg ? "1" : "0");
}

}  // namespace

TORCH_LIBRARY(fq, m) {
  m.def("prologue(Tensor x, Tensor? inv_scale, int beta, int bits, float clip_ratio) -> (Tensor, Tensor)");
  m.def("w4a4_linear(Tensor codes, Tensor delta, Tensor w_packed, Tensor w_scale, Tensor? bias, "
        "ScalarType? out_dtype=None) -> Tensor");
  m.def("w8a8_linear(Tensor codes, Tensor delta, Tensor w, Tensor w_scale, Tensor? bias, "
        "ScalarType? out_dtype=None) -> Tensor");
  m.def("w4a16_linear(Tensor x, Tensor w_packed, Tensor w_scale, Tensor? bias) -> Tensor");
  m.def("linear_cfg(Tensor codes, Tensor delta, Tensor w, Tensor w_scale, Tensor? bias, int wbits, int kind, "
        "int p0, int p1, int p2, ScalarType? out_dtype=None, int p3=0) -> Tensor");
  m.def("w4a16_cfg(Tensor x, Tensor w_packed, Tensor w_scale, Tensor? bias, int nt, int split, int wr=0, "
        "int lean=0) -> Tensor");
  m.def("quant_linear(Tensor x, Tensor? inv_scale, int beta, int bits, float clip_ratio, Tensor w, Tensor w_scale, "
        "Tensor? bias, ScalarType? out_dtype=None, int fuse=0) -> Tensor");
  m.def("quant_linear_fuses(Tensor like, int bits, int M, int K, int N, int fuse=1) -> bool");
  m.def("build_info() -> str", &build_info);
  m.def("set_tuning(str device, int[] rows) -> int", &set_tuning);
  m.def("heuristic_config(int wbits, int M, int K, int N, int sms, bool wgmma, bool native_s4=False) -> int[]",
        &heuristic_config);
}

TORCH_LIBRARY_IMPL(fq, CUDA, m) {
  m.impl("prologue", &prologue);
  m.impl("w4a4_linear", &w4a4_linear);
  m.impl("w8a8_linear", &w8a8_linear);
  m.impl("w4a16_linear", &w4a16_linear);
  m.impl("linear_cfg", &linear_cfg);
  m.impl("quant_linear", &quant_linear);
  m.impl("quant_linear_fuses", &quant_linear_fuses);
  m.impl("w4a16_cfg", &w4a16_cfg);
}
