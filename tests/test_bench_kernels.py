"""The kernel benchmark's policy-shape mode on CPU: reading the GEMM launches a policy run
recorded, timing each distinct shape once, and totalling them per call (GPU timings faked)."""
import json

import pytest

from fq.bench import kernels as kb

GROOT = [{"op": "w4a4", "M": 41, "K": 1536, "N": 1536, "launches": 192},
         {"op": "w4a16", "M": 1, "K": 1536, "N": 3072, "launches": 132},
         {"op": "w4a4", "M": 167, "K": 2048, "N": 49152, "launches": 1}]
OD8 = [{"op": "w8a8", "M": 41, "K": 1536, "N": 1536, "launches": 192},
       {"op": "w4a4", "M": 41, "K": 1536, "N": 1536, "launches": 64}]


def _record(tmp_path, name, arms, policy="groot_n17"):
    path = tmp_path / name
    path.write_text(json.dumps({"policy": policy, "arms": arms}))
    return path


def test_policy_gemm_shapes_reads_the_fq_arms_that_recorded_them(tmp_path):
    f = _record(tmp_path, "a.json", {"compiled_bf16": {"median_ms": 1.0}, "fq_w4a4": {"gemm_shapes": GROOT},
                                     "fq_w8a8": {"error": "died"}, "fq_w4a4_od8": {"gemm_shapes": OD8}})
    got = kb.policy_gemm_shapes([f])
    assert got == {"groot_n17.fq_w4a4": GROOT, "groot_n17.fq_w4a4_od8": OD8}


def test_policy_gemm_shapes_names_the_file_it_cannot_use(tmp_path):
    bad = tmp_path / "kernels.json"
    bad.write_text(json.dumps({"rows": []}))
    with pytest.raises(ValueError, match="kernels.json: not a policy-bench record"):
        kb.policy_gemm_shapes([bad])
    old = _record(tmp_path, "old.json", {"fq_w4a4": {"median_ms": 3.0}})
    with pytest.raises(ValueError, match="no fq arm with gemm_shapes in .*old.json"):
        kb.policy_gemm_shapes([old])
    odd = _record(tmp_path, "odd.json", {"fq_w4a4": {"gemm_shapes": [{**GROOT[0], "op": "w2a2"}]}})
    with pytest.raises(ValueError, match="odd.json: arm fq_w4a4: unknown GEMM op 'w2a2'"):
        kb.policy_gemm_shapes([odd])


def test_main_refuses_a_bad_policy_file_before_touching_the_gpu(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="x.json"):
        kb.main(["--policy-shapes", str(bad), "--out", str(tmp_path)])


def test_weighted_totals():
    rows = [{"op": "w4a4", "launches": 10, "w4a4_us": 5.0, "bf16_us": 4.0},
            {"op": "w4a16", "launches": 4, "w4a16_us": 2.5, "bf16_us": 7.0}]
    t = kb.weighted_totals(rows)
    assert t["fq_ms_per_call"] == pytest.approx((10 * 5.0 + 4 * 2.5) / 1e3)
    assert t["bf16_ms_per_call"] == pytest.approx((10 * 4.0 + 4 * 7.0) / 1e3)
    assert t["bf16_over_fq"] == pytest.approx(68 / 60) and t["launches"] == 14


def test_run_policy_shapes_times_each_distinct_shape_once(monkeypatch):
    calls = []

    def fake_shapes(shapes, ms, bw, rate, log=print):
        (name, (K, N)), = shapes.items()
        calls.append(("gemm", ms[0], K, N))
        return [{"bf16_us": 1e-3 * K * N / 1e3 + ms[0], "w4a4_us": 2.0 + ms[0], "w8a8_us": 3.0 + ms[0]}]

    def fake_w4a16(bw, log=print, shapes=()):
        (K, N, ms), = shapes
        calls.append(("w4a16", ms[0], K, N))
        return [{"bf16_us": 8.0, "w4a16_us": 4.0}]
    monkeypatch.setattr(kb, "run_shapes", fake_shapes)
    monkeypatch.setattr(kb, "w4a16_rows", fake_w4a16)
    out = kb.run_policy_shapes({"g.fq_w4a4": GROOT, "g.fq_w4a4_od8": OD8}, bw=3.0, rate=900.0, log=lambda *_: None)
    # M = 41, 1536 -> 1536 appears in both sets, as W4A4 and as W8A8: one timing serves all three
    assert sorted(calls) == sorted([("gemm", 41, 1536, 1536), ("gemm", 167, 2048, 49152), ("w4a16", 1, 1536, 3072)])
    g = out["g.fq_w4a4"]
    assert g["launches"] == 192 + 132 + 1
    assert g["fq_ms_per_call"] == pytest.approx((192 * 43.0 + 132 * 4.0 + 1 * 169.0) / 1e3)
    assert out["g.fq_w4a4_od8"]["rows"][0]["w8a8_us"] == 44.0


def test_select_shapes_takes_names_and_k_by_n():
    from fq.bench.kernels import SHAPES, select_shapes
    assert select_shapes("") == SHAPES
    got = select_shapes("pi05.exp.down, 2048x1024")
    assert list(got) == ["pi05.exp.down", "2048x1024"]
    assert got["pi05.exp.down"] == SHAPES["pi05.exp.down"] and got["2048x1024"] == (2048, 1024)
    with pytest.raises(ValueError, match="unknown shape 'pi05.nope'"):
        select_shapes("pi05.nope")


def test_wgmma_split_cfgs_only_where_the_tiles_leave_sms_idle():
    from fq.bench.kernels import wgmma_split_cfgs
    # GR00T's language model at 167 tokens, N = 2048: 64 x 64 tiles are 3 x 32 = 96 CTAs on 132 SMs
    cfgs = wgmma_split_cfgs(167, 6144, 2048, 132)
    assert cfgs and {c[0] for c in cfgs} == {3, 7}
    for kind, wgm, wgn, bn, split in cfgs:
        tiles = -(-167 // (64 * wgm)) * -(-2048 // (bn * wgn))  # counted again, by hand
        assert tiles < 132 and split >= 2 and tiles * split <= 264 and 6144 // 128 >= 2 * split
    assert (3, 1, 1, 64, 2) in cfgs and (3, 1, 1, 64, 3) not in cfgs  # 96 x 3 > 2 waves
    # a wide output already fills the GPU, and K of two chunks cannot be split keeping two each
    assert wgmma_split_cfgs(1024, 2048, 2048, 132) == []
    assert wgmma_split_cfgs(167, 256, 2048, 132) == []


def test_ra_cfgs_take_the_token_tiles_the_batch_needs_and_split_where_the_machine_idles():
    from fq.bench.kernels import RA_TILES, ra_cfgs
    # 41 tokens: the 48- and 64-token tiles; N = 1536 in 64 / 128 weight rows is 24 / 12 CTAs, so
    # every split that keeps two 128-channel chunks per CTA within two waves is listed
    cfgs = ra_cfgs(41, 1536, 1536, 132)
    assert {c[0] for c in cfgs} == {10} and {c[3] for c in cfgs} == {48, 64}
    assert {c[3] for c in ra_cfgs(16, 2048, 4096, 132)} == {16, 32, 48, 64}
    assert (10, 1, 1, 64) in cfgs and (10, 1, 2, 64) in cfgs and (10, 1, 1, 64, 6) in cfgs
    assert (10, 1, 1, 64, 8) not in cfgs  # 12 chunks: 8 CTAs would keep fewer than two each
    # 256 tokens, N = 4096: every tile up to 256 tokens; 64-token x 64-row tiles are 4 x 64 = 256
    # CTAs, a wave already, so that tile is not split
    cfgs = ra_cfgs(256, 2048, 4096, 132)
    assert {tuple(c[:4]) for c in cfgs} == {(10, *t) for t in RA_TILES if t[2] >= 64}
    assert not [c for c in cfgs if c[1:4] == (1, 1, 64) and len(c) == 5]
    for c in cfgs:
        if len(c) == 5:
            tiles = -(-256 // c[3]) * -(-4096 // (64 * c[2]))  # counted again, by hand
            assert tiles < 132 and tiles * c[4] <= 264 and 2048 // 128 >= 2 * c[4]
    # the persistent form (kind 11) only where a CTA gets several tiles: 1024 x 12288 in 128-row
    # tiles is 96 tile columns, 4-16 token tiles; at 256 tokens N = 4096 fills at most one wave
    assert [c for c in ra_cfgs(1024, 2048, 12288, 132) if c[0] == 11] == [(11, 1, 2, 64), (11, 1, 2, 128), (11, 1, 2, 256)]
    assert [c for c in ra_cfgs(712, 2048, 2048, 132) if c[0] == 11] == [(11, 1, 2, 64)]  # 192, 96, 48 tiles


def test_a_skipped_unit_takes_its_configurations_out_of_the_sweep():
    """The smoke run's units (fq.kernels.KIND_UNITS): a kind takes all its tiles, "10w3" only kind
    10's three-consumer ones; ints and strings name the same kinds; an unknown unit is refused."""
    from fq import kernels
    cfgs = kb.ra_cfgs(712, 2048, 2048, 132) + kb.wgmma_split_cfgs(41, 6144, 1536, 132) + [(1, 8, 2, 4), (9, 6, 2, 1)]
    assert {(c[0], c[2]) for c in cfgs if c[0] == 10} >= {(10, 1), (10, 2), (10, 3)} and any(c[0] == 11 for c in cfgs)
    assert kb.without_units(cfgs, ()) == cfgs
    kept = kb.without_units(cfgs, kernels.parse_kind_units("10w3"))
    assert kept == [c for c in cfgs if not (c[0] == 10 and c[2] == 3)] and len(kept) < len(cfgs)
    assert kb.without_units(cfgs, {"10"}) == [c for c in cfgs if c[0] != 10]  # with its three-consumer tiles
    assert kb.without_units(cfgs, {11, 9}) == kb.without_units(cfgs, kernels.parse_kind_units(" 11,9 "))
    assert not [c for c in kb.without_units(cfgs, {11, 9}) if c[0] in (9, 11)]
    assert kernels.kind_unit(10, 3) == "10w3" and kernels.kind_unit(10, 2) == "10" and kernels.kind_unit(3, 3) == "3"
    for bad in ("12", "10w2", "x"):
        with pytest.raises(ValueError, match=rf"--skip-kinds: unknown kernel kind '{bad}'"):
            kernels.parse_kind_units(f"8,{bad}", "--skip-kinds")
