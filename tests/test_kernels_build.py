"""CI's compile-only check: every kernel compiles for sm_80, 86, 87, 89 and 90 with the
environment's nvcc (no GPU needed); the build must not silently skip an architecture."""
import pytest

pytestmark = pytest.mark.slow


def test_build_script_compiles_every_kernel_for_all_five_architectures(kernels_check_build):
    rc, log, lib = kernels_check_build
    assert rc == 0, log[-3000:]
    for arch in ("sm_80", "sm_86", "sm_87", "sm_89", "sm_90"):
        assert arch in log, f"{arch} missing from the build log:\n{log[-2000:]}"
    assert lib.is_file(), log[-2000:]
