"""python -m fq.bench <name> [options]: runs fq.bench.<name>.main(options).

Names: kernels (native kernels vs stock PyTorch at the policies' GEMM shapes), policy
(whole-policy latency), overhead (the host CPU's work per compiled call, no GPU needed), and any
other module of this package that defines main(argv)."""
from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def _names() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules([str(Path(__file__).parent)]) if not m.name.startswith("_"))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        print("available:", ", ".join(_names()))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in _names():
        print(f"unknown benchmark '{name}' (known: {', '.join(_names())})", file=sys.stderr)
        return 2
    mod = importlib.import_module(f"{__package__}.{name}")
    if not hasattr(mod, "main"):
        print(f"fq.bench.{name} has no main(argv)", file=sys.stderr)
        return 2
    rc = mod.main(rest)
    return int(rc or 0)


if __name__ == "__main__":
    raise SystemExit(main())
