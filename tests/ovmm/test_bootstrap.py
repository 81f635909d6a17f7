"""The process set-up every entry point runs (ovmm.bootstrap)."""

import ctypes
import sys

import pytest
import torch

from ovmm import bootstrap

glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator only")


@glibc
def test_the_allocator_is_tuned_once_by_every_entry_points_set_up():
    bootstrap.prepare_process()  # the test session ran it already; idempotent
    assert bootstrap.tune_allocator() is True


@glibc
def test_pointbert_gives_the_same_bits_with_and_without_the_tuned_allocator():
    from moflo.config import get_config
    from moflo.pointbert import PointBertEncoder

    torch.manual_seed(0)
    encoder = PointBertEncoder(get_config("cpu_small").visual).eval()
    points = torch.rand(8, 2048, 6)
    mallopt = ctypes.CDLL("libc.so.6").mallopt
    with torch.inference_mode():
        tuned = encoder(points)
        # glibc's defaults: blocks over 128 KiB mapped fresh and unmapped when freed
        assert mallopt(bootstrap._M_MMAP_THRESHOLD, 128 * 1024) == 1
        assert mallopt(bootstrap._M_TRIM_THRESHOLD, 128 * 1024) == 1
        try:
            default = encoder(points)
        finally:
            mallopt(bootstrap._M_MMAP_THRESHOLD, bootstrap.MMAP_THRESHOLD_BYTES)
            mallopt(bootstrap._M_TRIM_THRESHOLD, bootstrap.TRIM_THRESHOLD_BYTES)
    torch.testing.assert_close(tuned, default, rtol=0, atol=0)


def test_the_allocator_keeps_its_defaults_when_asked(monkeypatch):
    monkeypatch.setattr(bootstrap, "_allocator_tuned", None)
    monkeypatch.setenv("OVMM_TUNE_MALLOC", "0")
    assert bootstrap.tune_allocator() is False
