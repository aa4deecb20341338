"""The float32 matmul precision of training: exact fp32 products, or bf16 products where the CPU has
bf16 GEMM kernels.

Settings (`run.matmul_precision`, `combou expert train --matmul-precision`):
    highest  every GEMM in fp32 (torch's default).
    bf16     every float32 GEMM on the CPU (nn.Linear's addmm, mm, bmm, baddbmm, their `out=` and
             in-place forms: the hand-written critic's too) rounds its inputs to bf16 and accumulates in
             fp32 in oneDNN's bf16 kernels: AMX tiles (Intel Sapphire Rapids and later) or AVX512_BF16
             (AMD Zen 4/5, Intel Cooper Lake). A CPU with neither stays fp32. Tensors, parameters,
             Adam's state, the Polyak update, log-densities, logsumexp and losses stay float32: only the
             products' inputs are rounded.
    auto     bf16 for the parts whose learning parity with fp32 was measured (BF16_PARITY) on a CPU with
             bf16 kernels; fp32 everywhere else.

Keys: `auto` is one experiment whatever the CPU (the precision is in no key, the manifest records what
each stage ran with); an explicit `highest` or `bf16` is a comparison someone asked for, so it is in the
key of every training stage and can be rerun beside the other (`key_entry`).

The switch is `torch.backends.mkldnn.matmul.fp32_precision` (torch >= 2.9), the oneDNN-only one:
it does not touch CUDA's TF32 flags, as `torch.set_float32_matmul_precision("medium")` would. Measured
with torch 2.13.0, 1 thread: on an Intel Xeon (Sapphire Rapids, AMX) every GEMM form of the step takes
bf16 (relative error of a 1024x256x256 product 2.4e-3 against 2.9e-7 in fp32) at 2.9-5.6x the fp32
rate; on an AMD EPYC of family 26 (Zen 5, AVX512_BF16, no AMX) at 2.2x (bench/matmul_precision.py,
docs/performance.md).
"""

from __future__ import annotations

import contextlib
import functools
from typing import Iterator, Optional

import torch

from .errors import CombouError

MATMUL_PRECISIONS = ("highest", "bf16", "auto")
RESOLVED = ("highest", "bf16")

# The parts (trainers) whose learning with bf16 products matched fp32's, and the evidence. `auto` gives
# bf16 to these only. Not here: online SAC (expert training), with no parity run.
BF16_PARITY: dict[str, str] = {
    "train_dynamics": "cpu profile, hopper, seeds 0-2: elite holdout MSE 0.0427±0.0024 (bf16) against "
                      "0.0424±0.0020 (fp32), per seed within 2% (docs/performance.md, 'Learning parity')",
    "train_reward": "same runs: elite holdout MSE 2.25e-4±0.41e-4 against 2.37e-4±0.41e-4",
    "train_combo": "study profile, hopper b1, seeds 0-2: final 52.8±19.9 (bf16) against 52.0±16.9 (fp32), "
                   "q/data within 1.2% per seed (results/bf16-parity); walker2d b1 and v1: results/README.md",
}

_TORCH_VALUE = {"highest": "ieee", "bf16": "bf16"}  # our names -> torch's fp32_precision values


def check_setting(value: object, where: str = "matmul_precision") -> str:
    if value not in MATMUL_PRECISIONS:
        raise CombouError(f"{where}: must be one of {list(MATMUL_PRECISIONS)}, got {value!r}")
    return str(value)


def cpu_model(cpuinfo: Optional[str] = None) -> str:
    """The CPU's model name as /proc/cpuinfo gives it, with its family and model numbers ("AMD EPYC
    (family 25, model 1)", "Intel(R) Xeon(R) Processor (family 6, model 143)"): recorded with every
    artifact, since the same key gives other numbers on another CPU's kernels. The numbers are there
    because a hypervisor may show no more of the name than that, and "AMD EPYC" is then every
    generation from Zen 1 (family 23) to Zen 3 and 4 (family 25), at different speeds."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if fields:
                break  # the first processor's block is enough
            continue
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name")
    if not name:
        import platform

        return platform.processor() or "unknown"
    if "cpu family" in fields and "model" in fields:
        return f"{name} (family {fields['cpu family']}, model {fields['model']})"
    return name


def amx_supported() -> bool:
    """Whether this CPU has AMX tiles (Intel Sapphire Rapids and later)."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(probe()) if probe is not None else False


def bf16_kernels() -> bool:
    """Whether oneDNN has bf16 GEMM kernels on this CPU: AMX, or AVX512_BF16 (torch's own probes of the
    CPU's feature bits, as oneDNN dispatches on them)."""
    probe = getattr(torch.cpu, "_is_avx512_bf16_supported", None)
    return amx_supported() or (bool(probe()) if probe is not None else False)


def resolve(setting: str, part: str, device: str | torch.device = "cpu") -> str:
    """`highest` or `bf16`: what `setting` means for `part` ("train_combo", "train_dynamics", ...) on
    `device` on this machine."""
    check_setting(setting)
    if setting == "highest" or torch.device(device).type != "cpu" or not bf16_kernels():
        return "highest"
    if setting == "auto":
        return "bf16" if part in BF16_PARITY else "highest"
    return "bf16"


def key_entry(setting: str) -> dict[str, str]:
    """What an artifact key of a training stage holds about the precision: nothing under `auto` (one
    experiment on every CPU, the manifest says what ran), the setting itself when it was asked for."""
    check_setting(setting)
    return {} if setting == "auto" else {"matmul_precision": setting}


@functools.lru_cache(maxsize=None)
def bf16_rounds_products() -> bool:
    """Whether the `bf16` setting rounds float32 GEMM inputs to bf16 on this CPU, measured once per
    process on one 256x256x256 product. AMX does (relative error ~2e-3). oneDNN's AVX512_BF16 path
    does not here (AMD EPYC family 26, torch 2.13.0): it keeps fp32 products (~3e-7) and runs them at
    ~2.2x MKL's fp32 rate, so on that CPU `bf16` is a faster fp32, not a bf16 experiment."""
    if not bf16_kernels():
        return False
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(256, 256, generator=g), torch.randn(256, 256, generator=g)
    with matmul_precision("bf16"):
        out = a @ b
    ref = a.double() @ b.double()
    return float((out.double() - ref).norm() / ref.norm()) > 1e-4


def products(resolved: str) -> str:
    """What the GEMM products of a stage run at `resolved` were: "bf16" (inputs rounded) or "fp32"."""
    return "bf16" if resolved == "bf16" and bf16_rounds_products() else "fp32"


def current() -> str:
    """The precision float32 CPU GEMMs run at now (`highest` or `bf16`)."""
    return "bf16" if torch.backends.mkldnn.matmul.fp32_precision == "bf16" else "highest"


@contextlib.contextmanager
def matmul_precision(resolved: str) -> Iterator[str]:
    """Run the block with float32 CPU GEMMs at `resolved` ("highest" or "bf16"), then restore the
    previous setting (also on an exception). The flag is process-wide: stages running in threads of
    one process at once share it."""
    if resolved not in RESOLVED:
        raise CombouError(f"matmul precision: must be one of {list(RESOLVED)} here, got {resolved!r}")
    flag = torch.backends.mkldnn.matmul
    before = flag.fp32_precision
    flag.fp32_precision = _TORCH_VALUE[resolved]
    try:
        yield resolved
    finally:
        flag.fp32_precision = before
