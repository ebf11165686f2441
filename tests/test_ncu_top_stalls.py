"""kernels/tools/ncu_top_stalls.py on a small source-page export written here: the instructions
ranked by their stall samples, the reasons summed, and a clear error on a file without them."""
import csv
import importlib.util
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "kernels" / "tools" / "ncu_top_stalls.py"
spec = importlib.util.spec_from_file_location("ncu_top_stalls", TOOL)
tool = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tool)

HDR = ["Address", "Source", "Warp Stall Sampling (All Samples)", "Warp Stall Sampling (Not-issued Samples)",
       "stall_long_sb", "stall_long_sb (Not Issued)", "stall_wait"]


def export(path, rows, hdr=HDR):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["==PROF== Connected to process 1"])  # ncu's preamble before the table
        w.writerow(hdr)
        w.writerows(rows)
    return path


def test_ranks_instructions_and_sums_reasons(tmp_path, capsys):
    rows = [["0x10", "LDG.E R2, [R4]", "1,200", "1,100", "1,000", "990", "200"],
            ["0x20", "NANOSLEEP 0x20", "300", "300", "0", "0", "300"],
            ["0x30", "FMUL R1, R2, R3", "", "", "", "", ""]]
    assert tool.main([str(export(tmp_path / "s.csv", rows)), "--top", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("1500 samples over 2 instructions")
    assert out[1] == "stall reasons: long_sb 66.7%, wait 33.3%"
    assert "80.0%" in out[2] and "LDG.E" in out[2] and "NANOSLEEP" in out[3] and len(out) == 4


def test_a_file_without_the_sampling_column_is_named(tmp_path):
    path = export(tmp_path / "t.csv", [["0x10", "EXIT", "1"]], hdr=["Address", "Source", "Instructions Executed"])
    with pytest.raises(SystemExit, match="t.csv: no 'Warp Stall Sampling"):
        tool.main([str(path)])
