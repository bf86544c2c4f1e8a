"""Numeric precision and the machine record: ``precision='auto'`` resolved from the hardware's capabilities.

Every config that picks a precision (training recipes, co-training, the behaviour watermark) takes 'auto' (the
default), 'bf16' (autocast) or 'fp32'. 'auto' resolves here from capabilities alone, never from a timing, so the
same recipe on the same kind of machine always trains in the same precision (one config, one model):

- CUDA: bf16 where the GPU supports it (``torch.cuda.is_bf16_supported()``), else fp32.
- CPU: bf16 where it computes bf16 natively (AVX512-BF16 or AMX: ``torch.cpu``'s capability checks, which read
  CPUID), else fp32. Without them bf16 autocast is emulated and about 18x slower (facts.md: 11.4 s against 0.6 s
  per training step).

A resumed training run keeps the precision it started in (training/trainer.py reads its train_config.json).
``probe`` times both precisions on this CPU for the precision benchmark; no decision reads it.

The choice never changes what a cache entry is called (``runconfig.HASH_FIXED``): a model trained in bf16 on one
machine is the same cache entry as in fp32 on another. What a run resolved to is written beside its config
(``precision_resolved`` in train_config.json, co-training records) and in :func:`machine_record`, which every
results file carries.
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import time
from pathlib import Path

import torch

PRECISIONS = ("auto", "bf16", "fp32")


def native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX tiles)."""
    cpu = torch.cpu
    checks = [getattr(cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(f()) for f in checks if f is not None)


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo; the platform's processor string elsewhere)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _probe_seconds(dtype: torch.dtype | None, rows: int = 2048, repeats: int = 3) -> float:
    net = torch.nn.Sequential(torch.nn.Linear(256, 512), torch.nn.GELU(), torch.nn.Linear(512, 256))
    x = torch.randn(rows, 256)
    ctx = (lambda: torch.autocast("cpu", dtype=dtype)) if dtype is not None else contextlib.nullcontext
    best = float("inf")
    for i in range(repeats + 1):  # the first pass warms up kernels and allocations
        t = time.perf_counter()
        with ctx():
            loss = net(x).float().square().mean()
        loss.backward()
        if i:
            best = min(best, time.perf_counter() - t)
    return best


@functools.lru_cache(maxsize=None)
def probe() -> dict:
    """The CPU probe's seconds per pass in fp32 and bf16 autocast (measured once per process)."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return {"fp32_s": _probe_seconds(None), "bf16_s": _probe_seconds(torch.bfloat16)}


@functools.lru_cache(maxsize=None)
def auto_precision(device_type: str = "cpu") -> str:
    """What 'auto' means on this process's ``device_type`` ('cpu' or 'cuda'): 'bf16' or 'fp32'."""
    env = os.environ.get("GUARDVLA_PRECISION", "")
    if env:
        if env not in ("bf16", "fp32"):
            raise ValueError(f"GUARDVLA_PRECISION must be 'bf16' or 'fp32', got {env!r}")
        return env
    if device_type == "cuda":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if native_bf16() else "fp32"


def resolve(precision: str, device: torch.device | str | None = None) -> str:
    """'bf16' or 'fp32' for a config's precision ('auto' resolved for ``device``, CPU by default)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    kind = torch.device(device).type if device is not None else ("cuda" if torch.cuda.is_available() else "cpu")
    return auto_precision(kind)


def autocast(precision: str, device: torch.device):
    """bf16 autocast on ``device`` when ``precision`` resolves to bf16 there, else a no-op context."""
    if resolve(precision, device) != "bf16":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def machine_record() -> dict:
    """What every results file says of the machine that made it: CPU model and capability, native bf16, what
    'auto' chose, cores, threads, torch, and the GPU when there is one."""
    rec = {"cpu": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
           "native_bf16": native_bf16(), "auto_precision": auto_precision("cpu"), "cpu_count": os.cpu_count(),
           "threads": torch.get_num_threads(), "torch": torch.__version__, "platform": platform.platform()}
    if torch.cuda.is_available():
        rec["gpu"] = torch.cuda.get_device_name(0)
        rec["auto_precision_cuda"] = auto_precision("cuda")
    return rec
