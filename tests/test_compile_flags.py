"""`dp.use_fast_cpu_compile`: adds XLA's two flags, each unless the user's XLA_FLAGS already
set it either way, and keeps the user's other flags."""

import os

import diffpose as dp

FUSION = "--xla_cpu_use_fusion_emitters=false"
LEVEL = "--xla_backend_optimization_level=1"


def test_adds_the_flags_and_keeps_other_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert dp.use_fast_cpu_compile()
    flags = os.environ["XLA_FLAGS"].split()
    assert flags == ["--xla_force_host_platform_device_count=2", FUSION, LEVEL]
    assert dp.use_fast_cpu_compile()  # idempotent
    assert os.environ["XLA_FLAGS"].split() == flags


def test_respects_the_users_choice(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert not dp.use_fast_cpu_compile()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_cpu_use_fusion_emitters=true", LEVEL]
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=2")
    assert not dp.use_fast_cpu_compile()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_backend_optimization_level=2", FUSION]
    monkeypatch.setenv("XLA_FLAGS", f"{LEVEL} {FUSION}")
    assert dp.use_fast_cpu_compile()
    assert os.environ["XLA_FLAGS"].split() == [LEVEL, FUSION]


def test_without_xla_flags(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert dp.use_fast_cpu_compile()
    assert os.environ["XLA_FLAGS"].split() == [FUSION, LEVEL]
