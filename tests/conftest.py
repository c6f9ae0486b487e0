import os
from pathlib import Path

import pytest
import torch

from starnetd.model.checkpoint import load_model
from starnetd.model.starnet import StarNet
from starnetd.research import data

PROJECT = Path(__file__).resolve().parent.parent
MODELS = PROJECT / "models"


@pytest.fixture(scope="session")
def data_root() -> Path:
    # No skip: the data is part of the test environment (../shared beside the clone, or
    # $STARNET_DATA); a missing data root must fail loudly.
    return data.resolve_data_root(None)


@pytest.fixture(scope="session")
def zara1_test(data_root):
    return data.load_split(data_root, "zara1", "test")


@pytest.fixture(scope="session")
def random_model() -> StarNet:
    torch.manual_seed(0)
    return StarNet().eval()


@pytest.fixture(scope="session")
def zara1_model():
    model, _ = load_model(MODELS / "starnet-zara1.pt")
    return model


@pytest.fixture(scope="session")
def native_kernels():
    """The fused decoder's native kernels, built for this CPU (a minute the first time on a
    machine, cached after). No skip: setup.sh installs the compiler; a failed build fails."""
    from starnetd.model import native

    return native.load()


@pytest.fixture
def other_activation(native_kernels):
    """native_kernels with the cells' activation run by the loops this build does not default
    to (kernels.cpp use_activation: "avx2" or "generic"), set back after the test: each is
    checked on every CPU (all of them here have AVX2 and FMA)."""
    default = native_kernels.activation()
    native_kernels.use_activation("generic" if default == "avx2" else "avx2")
    yield native_kernels
    native_kernels.use_activation(default)


@pytest.fixture
def sched_idle_threads():
    """-> a function: the ids of this process's threads at SCHED_IDLE now."""

    def at_sched_idle() -> set[int]:
        ids = set()
        for tid in map(int, os.listdir("/proc/self/task")):
            try:
                if os.sched_getscheduler(tid) == os.SCHED_IDLE:
                    ids.add(tid)
            except OSError:  # the thread ended meanwhile
                pass
        return ids

    return at_sched_idle
