"""Instruction mix of each kernel's main loop, from the SASS of a build (no GPU needed).

    python kernels/tools/sass_loop.py [--lib kernels/build/libfq_kernels.so] [FILTER ...]

Needs `cuobjdump` and `nvdisasm` on the PATH (CUDA toolkit, or the PyPI wheels
nvidia-cuda-cuobjdump and nvidia-cuda-nvdisasm). For every kernel whose mangled name contains
all FILTER strings, the loop is the backward branch's body holding the most MMA instructions;
prints its length and its most frequent opcodes. docs/kernels.md ("Lean stage issue") quotes
these counts for kinds 1 and 9.
"""
from __future__ import annotations

import argparse
import collections
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
INS = re.compile(r"\s*/\*([0-9a-f]{4,})\*/\s+(.*?);")
MMA = ("IMMA", "HMMA", "WGMMA", "HGMMA", "IGMMA")


def sass(lib: Path) -> str:
    for tool in ("cuobjdump", "nvdisasm"):
        if shutil.which(tool) is None:
            sys.exit(f"sass_loop: {tool} not found on the PATH (CUDA toolkit, or pip's nvidia-cuda-{tool})")
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["cuobjdump", "-xelf", "all", str(lib.resolve())], cwd=tmp, check=True, capture_output=True)
        return "".join(subprocess.run(["cuobjdump", "-sass", str(c)], check=True, capture_output=True,
                                      text=True).stdout for c in sorted(Path(tmp).glob("*.cubin")))


def main_loop(body: str) -> tuple[int, int, collections.Counter] | None:
    """(length, MMA count, opcode counts) of the loop with the most MMAs, or None."""
    ins = [(int(m.group(1), 16), m.group(2).strip()) for m in map(INS.match, body.split("\n")) if m]
    at = {a: i for i, (a, _) in enumerate(ins)}
    best = None
    for i, (a, text) in enumerate(ins):
        tgt = re.search(r"BRA\b.*?0x([0-9a-f]+)\s*$", text)
        if not tgt or int(tgt.group(1), 16) >= a or int(tgt.group(1), 16) not in at:
            continue
        ops = [t.split()[1] if t.startswith("@") else t.split()[0] for _, t in ins[at[int(tgt.group(1), 16)]:i + 1]]
        n_mma = sum(o.startswith(MMA) for o in ops)
        if n_mma and (best is None or n_mma > best[1]):
            best = (len(ops), n_mma, collections.Counter(o.split(".")[0] for o in ops))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lib", type=Path, default=ROOT / "kernels" / "build" / "libfq_kernels.so")
    ap.add_argument("filters", nargs="*")
    args = ap.parse_args(argv)
    for fn in re.split(r"\n\s*Function : ", sass(args.lib))[1:]:
        name, body = fn.split("\n", 1)
        if all(f in name for f in args.filters) and (loop := main_loop(body)):
            n, n_mma, ops = loop
            print(f"{name}\n  loop {n} instructions, {n_mma} MMA: "
                  + ", ".join(f"{o} {c}" for o, c in ops.most_common(10)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
