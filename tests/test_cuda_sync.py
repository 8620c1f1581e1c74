"""decafsim.data._cuda_sync: the generate workers' CUDA wait mode, against a stand-in driver (no GPU here)."""

import ctypes

import pytest

from decafsim.data import _cuda_sync
from decafsim.errors import SceneError


class FakeDriver:
    """The five driver calls set_blocking_sync makes; records (device, flags) of each flag call."""

    def __init__(self, devices=2, init=0, refuse=()):
        self.devices, self.init, self.refuse, self.calls = devices, init, set(refuse), []

    def cuInit(self, flags):
        return self.init

    def cuDeviceGetCount(self, count_ref):
        ctypes.cast(count_ref, ctypes.POINTER(ctypes.c_int))[0] = self.devices
        return 0

    def cuDeviceGet(self, device_ref, ordinal):
        ctypes.cast(device_ref, ctypes.POINTER(ctypes.c_int))[0] = 100 + ordinal
        return 0

    def cuDevicePrimaryCtxSetFlags_v2(self, device, flags):
        self.calls.append((device.value, flags))
        return 708 if device.value in self.refuse else 0  # 708: CUDA_ERROR_PRIMARY_CONTEXT_ACTIVE (old drivers)


def test_blocking_sync_sets_every_primary_context(monkeypatch):
    """Every device's primary context gets CU_CTX_SCHED_BLOCKING_SYNC (4); a refusal, a failed cuInit or
    no device gives False; no driver library gives False without raising."""
    fake = FakeDriver(devices=2)
    monkeypatch.setattr(_cuda_sync.ctypes, "CDLL", lambda name: fake)
    assert _cuda_sync.set_blocking_sync() is True
    assert fake.calls == [(100, 4), (101, 4)], fake.calls
    for driver in (FakeDriver(devices=2, refuse={101}), FakeDriver(init=100), FakeDriver(devices=0)):
        monkeypatch.setattr(_cuda_sync.ctypes, "CDLL", lambda name, d=driver: d)
        assert _cuda_sync.set_blocking_sync() is False
    monkeypatch.undo()
    assert _cuda_sync.set_blocking_sync("libdoes-not-exist.so.0") is False


def test_requested_reads_the_environment(monkeypatch):
    monkeypatch.delenv(_cuda_sync.ENV, raising=False)
    assert _cuda_sync.requested() is True, "blocking waits are the default"
    monkeypatch.setenv(_cuda_sync.ENV, "Blocking")
    assert _cuda_sync.requested() is True
    monkeypatch.setenv(_cuda_sync.ENV, "spin")
    assert _cuda_sync.requested() is False
    monkeypatch.setenv(_cuda_sync.ENV, "yield")
    with pytest.raises(SceneError, match="DECAFSIM_CUDA_SYNC"):
        _cuda_sync.requested()
