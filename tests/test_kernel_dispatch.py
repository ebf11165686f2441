"""The automatic kernel choice (kind 0 where no dispatch-table entry applies) on a machine without a
GPU: `fq::heuristic_config` of the compile-only build (kernels/build.sh --check), which runs the
same host code as `fq::w4a4_linear` / `w8a8_linear`, with the SM count and the wgmma capability
given. Each choice is also handed to `fq::set_tuning`, whose row check refuses a configuration the
build has no kernel instance for, so a rule can never pick a kernel that does not exist. The
library is loaded in a subprocess: it registers torch.ops.fq, which a GPU build may already hold
in the test process."""
import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

QUERY = r"""
import json, sys, torch
torch.ops.load_library(sys.argv[1])
out = []
for q in json.loads(sys.stdin.read()):
    cfg = list(torch.ops.fq.heuristic_config(*q))
    bits, M, K, N = q[:4]
    try:  # the table's row check: the kernel instance exists, the split fits K
        torch.ops.fq.set_tuning("heuristic-check", [bits, M, K, N, *cfg])
        bad = ""
    except RuntimeError as e:
        bad = str(e).splitlines()[0]
    out.append([cfg, bad])
print(json.dumps(out))
"""


def heuristic(lib, queries):
    r = subprocess.run([sys.executable, "-c", QUERY, str(lib)], input=json.dumps(queries),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def lib(kernels_check_build):
    rc, log, path = kernels_check_build
    assert rc == 0 and path.is_file(), log[-3000:]
    return path


H100 = 132  # SMs of the H100 / H200

# (bits, M, K, N, SMs, wgmma, native s4) -> [kind, p0, p1, p2, split], from the rules' own terms in
# docs/kernels.md ("Dispatch"): the token tile (kind 10: 1, warpgroups, tokens), tiles and waves
CASES = [
    # kind 10 above 64 tokens: 128 weight rows per CTA, the token tile of the fewest weighted waves
    ((4, 256, 2048, 4096, H100, True, False), [10, 1, 2, 64, 0]),     # 128 tiles of 64: one wave
    ((4, 256, 1536, 4608, H100, True, False), [10, 1, 2, 128, 0]),    # 144 of 64 take two waves, 72 of 128 one
    ((4, 1024, 2048, 12288, H100, True, False), [10, 1, 2, 256, 0]),  # 384 of 256 (3 waves) vs 768 of 128 (6)
    ((4, 1024, 2048, 2048, H100, True, False), [10, 1, 2, 128, 0]),
    ((4, 167, 2048, 12288, H100, True, False), [10, 1, 2, 64, 0]),    # no 256-token tile for 167 tokens
    ((4, 167, 6144, 2048, H100, True, False), [10, 1, 2, 64, 2]),     # 48 tiles: split-K in two
    ((4, 100, 4096, 1024, H100, True, False), [10, 1, 2, 64, 4]),     # 16 tiles: four (at most 4 above 64)
    # kind 10 at 64 tokens or fewer: every shape above 32 tokens, with one consumer warpgroup (64
    # weight rows) where those tiles make one wave; wide outputs or long K at 32 tokens or fewer
    ((4, 16, 2048, 12288, H100, True, False), [10, 1, 2, 16, 0]),
    ((4, 41, 1536, 4608, H100, True, False), [10, 1, 1, 48, 0]),      # 72 tiles of 64 rows
    ((4, 41, 6144, 1536, H100, True, False), [10, 1, 1, 48, 4]),      # 24 tiles: split 4 (its H100 entry)
    ((4, 50, 1024, 8192, H100, True, False), [10, 1, 1, 64, 0]),      # 128 tiles: one wave
    ((4, 50, 2048, 32768, H100, True, False), [10, 1, 2, 64, 0]),     # 512 tiles of 64 rows: two warpgroups
    ((4, 64, 2048, 4096, H100, True, False), [10, 1, 1, 64, 2]),      # 64 tiles: split 2
    ((4, 64, 2048, 2048, H100, True, False), [10, 1, 1, 64, 4]),      # 32 tiles: split 4
    ((4, 16, 16384, 2048, H100, True, False), [10, 1, 2, 16, 8]),     # 16 tiles, K >= 16384: split 8
    # the small-M kernel keeps the narrow outputs at short K up to 32 tokens (and every INT8 one at
    # 16 tokens)
    ((4, 16, 1536, 4608, H100, True, False), [1, 2, 4, 1, 0]),        # N >= 4608 at 16 tokens: 64-row CTAs
    ((4, 32, 2048, 2048, H100, True, False), [1, 4, 2, 1, 0]),        # 32-token groups
    ((8, 16, 2048, 12288, H100, True, False), [1, 2, 4, 1, 0]),
    # INT8 above 64 tokens stays on kind 3 (split-K from K = 4096)
    ((8, 256, 6144, 2048, H100, True, False), [3, 1, 2, 64, 2]),
    # no wgmma (sm_80-89): the small-M kernel at every M, INT4 on the native s4 MMA where asked
    ((4, 256, 2048, 4096, 128, False, True), [2, 8, 2, 1, 0]),
    ((4, 256, 2048, 4096, 128, False, False), [1, 8, 2, 1, 0]),
]


def test_heuristic_choices_of_the_documented_rules(lib):
    got = heuristic(lib, [list(q) for q, _ in CASES])
    wrong = [(q, want, cfg) for (q, want), (cfg, _) in zip(CASES, got) if cfg != want]
    assert not wrong, wrong
    assert all(bad == "" for _, bad in got), got


def test_every_heuristic_choice_names_a_kernel_the_build_has(lib):
    """Over the policies' GEMM shapes, odd ones, token counts from 1 to 4096 and several SM counts,
    with and without wgmma: every automatic choice passes the dispatch table's row check (its
    kernel instance exists, its split fits K), kind 10 only for INT4 on wgmma, the native s4 MMA
    only without wgmma."""
    import random
    shapes = [(2048, 2048), (2048, 4096), (2048, 12288), (6144, 2048), (2048, 49152), (1536, 4608),
              (1536, 6144), (6144, 1536), (1536, 1536), (1024, 8192), (4096, 1024), (2048, 32768),
              (16384, 2048), (1024, 2560), (2048, 1024), (96, 40), (1000, 3000), (4100, 130)]
    ms = [1, 7, 8, 15, 16, 17, 31, 32, 33, 41, 47, 48, 49, 50, 63, 64, 65, 100, 127, 128, 129, 167, 191,
          192, 193, 255, 256, 257, 712, 1024, 4096]
    queries = [[bits, m, k, n, sms, wg, s4] for bits in (4, 8) for m in ms for k, n in shapes
               for sms, wg, s4 in ((132, True, False), (114, True, False), (16, True, False),
                                   (128, False, True), (46, False, False))]
    random.Random(0).shuffle(queries)
    got = heuristic(lib, queries)
    refused = [(q, cfg, bad) for q, (cfg, bad) in zip(queries, got) if bad]
    assert not refused, refused[:5]
    for q, (cfg, _) in zip(queries, got):
        bits, wg, s4 = q[0], q[5], q[6]
        assert cfg[0] in ((1, 3, 10) if wg else ((2,) if bits == 4 and s4 else (1,))), (q, cfg)
        assert cfg[0] != 10 or bits == 4, (q, cfg)


ROWS = r"""
import json, sys, torch
torch.ops.load_library(sys.argv[1])
out = []
for row in json.loads(sys.stdin.read()):
    try:
        torch.ops.fq.set_tuning("row-check", row)
        out.append("")
    except RuntimeError as e:
        out.append(str(e).splitlines()[0])
print(json.dumps(out))
"""


def test_table_rows_name_the_persistent_and_three_warpgroup_instances(lib):
    """The row check of a dispatch table (fq::set_tuning) knows kind 11, the persistent register-A
    tiles (two warpgroups, 64 / 128 / 256 tokens, no split, INT4), and kind 10's three-warpgroup
    tiles (64 / 128 tokens, split-K allowed): what the sweeps may write, the build must launch."""
    rows = [[4, 712, 2048, 2048, 11, 1, 2, bt, 0] for bt in (64, 128, 256)]
    rows += [[4, 712, 2048, 2048, 10, 1, 3, bt, 0] for bt in (64, 128)] + [[4, 167, 2048, 2048, 10, 1, 3, 128, 4]]
    bad = [[4, 712, 2048, 2048, 11, 1, 2, 128, 2],   # a split
           [4, 712, 2048, 2048, 11, 1, 1, 128, 0],   # one warpgroup
           [4, 712, 2048, 2048, 11, 1, 2, 48, 0],    # no 48-token persistent tile
           [8, 712, 2048, 2048, 11, 1, 2, 128, 0],   # INT8 weights
           [4, 712, 2048, 2048, 10, 1, 3, 256, 0]]   # three warpgroups hold at most 128 tokens
    r = subprocess.run([sys.executable, "-c", ROWS, str(lib)], input=json.dumps(rows + bad),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got[:len(rows)] == [""] * len(rows), got
    says = got[len(rows):]
    assert "takes no split" in says[0] and all(says[1:]), says
    assert "INT4 weights only" in says[3] and "no such wgmma tile" in says[4], says
