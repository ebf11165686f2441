"""Module-scoped fixtures shared by the policy-adapter tests (tests/test_adapters_*.py).

A test module sets ``ADAPTER`` (the adapter class) and ``N_CAL``, ``N_HELD``, ``RESERVOIR``, then
imports these fixtures by name; each module gets its own tiny policy, sites and statistics.
"""
import pytest
import torch

from fq.model import calibrate
from fq.qlinear import QuantLinear, WeightOnlyLinear, fuse_site_gemms


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny models are overhead-bound: one OpenMP thread avoids spin-waiting on a shared 2-core box."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def adapter(request):
    mod = request.module
    return mod.ADAPTER(calibration_count=mod.N_CAL, heldout_count=mod.N_HELD)


@pytest.fixture(scope="module")
def policy(adapter):
    return adapter.load("tiny")


@pytest.fixture(scope="module")
def specs(adapter, policy):
    return adapter.sites(policy)


@pytest.fixture(scope="module")
def stats(request, adapter, policy, specs):
    return calibrate(policy.model, specs, adapter.run(policy), adapter.calibration_batches(policy, None),
                     reservoir=request.module.RESERVOIR)


@pytest.fixture(scope="module")
def reference(adapter, policy):
    return adapter.heldout_outputs(policy, None)


def fuse_into_deployment_layout(model, sites) -> int:
    """fuse_site_gemms on a quantized tiny policy, checked: every multi-consumer site fused, the
    one AdaLN/adaRMS site a single stacked W4A16 GEMV whose consumers' codes are views of it.
    Returns the number of fused sites."""
    def multi(kind):
        return sum(sum(isinstance(m, kind) for m in qs.modules.values()) > 1 for qs in sites)
    n_fused = multi(QuantLinear) + multi(WeightOnlyLinear)
    assert multi(WeightOnlyLinear) == 1 and fuse_site_gemms(model) == n_fused
    ada = [m for m in model.modules() if isinstance(m, WeightOnlyLinear)]
    stack = ada[0].stacked
    assert all(m.stacked is stack for m in ada) and stack.out_features == sum(m.out_features for m in ada)
    assert all(m.weight_codes.data_ptr() == stack.weight_codes[m.columns[0]:].data_ptr() for m in ada)
    return n_fused
