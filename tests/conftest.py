import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU (run on the device machine)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def rng():
    """A fresh, logged seed per test: inputs are new each run, failures reproducible from the log."""
    seed = int.from_bytes(os.urandom(4), "little")
    print(f"seed={seed}")
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="session")
def kernels_check_build():
    """`kernels/build.sh --check` (every kernel for sm_80, 86, 87, 89 and 90, no GPU needed), run once
    per test session: (return code, log, the library it links)."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHON": sys.executable}
    r = subprocess.run(["bash", str(root / "kernels" / "build.sh"), "--check"],
                       cwd=root, env=env, capture_output=True, text=True, timeout=1200)
    return r.returncode, r.stdout + r.stderr, root / "kernels" / "build" / "check" / "libfq_kernels.so"
