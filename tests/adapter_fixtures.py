"""Module-scoped fixtures shared by the policy-adapter tests (tests/test_adapters_*.py).

A test module sets ``ADAPTER`` (the adapter class) and ``N_CAL``, ``N_HELD``, ``RESERVOIR``, then
imports these fixtures by name; each module gets its own tiny policy, sites and statistics.
"""
import pytest
import torch

from fq.model import calibrate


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
