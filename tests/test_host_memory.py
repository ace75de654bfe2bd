"""The glibc allocator tuning is casa's where casa owns the process, opt-in where nerfstudio's commands load the
model, and never with CASA_MALLOC_TUNING=0."""

from __future__ import annotations

import sys

import pytest

from casa_plugin.ns import host_memory


@pytest.fixture()
def fake_libc(monkeypatch):
    calls = []

    class FakeLibc:
        def __init__(self, *args):
            self.mallopt = self

        def __call__(self, param, value):
            calls.append((param, value))
            return 1

    monkeypatch.setattr(host_memory, "_applied", False)
    monkeypatch.setattr(host_memory.ctypes, "CDLL", FakeLibc)
    monkeypatch.setattr(sys, "platform", "linux")
    return calls


@pytest.mark.parametrize("setting, by_default, applied", [
    (None, True, True),     # casa train / demo / ablate's trainings
    (None, False, False),   # ns-train, ns-viewer, ns-render loading a casa model
    ("1", False, True),     # opted in
    ("0", True, False),     # turned off
])
def test_who_applies_the_tuning(fake_libc, monkeypatch, setting, by_default, applied):
    if setting is None:
        monkeypatch.delenv("CASA_MALLOC_TUNING", raising=False)
    else:
        monkeypatch.setenv("CASA_MALLOC_TUNING", setting)
    assert host_memory.keep_freed_memory(by_default=by_default) is applied
    expected = [(host_memory.M_MMAP_THRESHOLD, host_memory.MMAP_THRESHOLD_MAX),
                (host_memory.M_TRIM_THRESHOLD, host_memory.TRIM_THRESHOLD)] if applied else []
    assert fake_libc == expected
