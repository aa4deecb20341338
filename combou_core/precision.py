"""The float32 matmul precision of training: exact fp32 products, or bf16 products on AMX.

Settings (`run.matmul_precision`, `combou expert train --matmul-precision`):
    highest  every GEMM in fp32 (torch's default).
    bf16     every float32 GEMM on the CPU (nn.Linear's addmm, mm, bmm, baddbmm, their `out=` and
             in-place forms: the hand-written critic's too) rounds its inputs to bf16 and accumulates in
             fp32 on oneDNN's AMX tiles; only where the CPU has AMX (the case measured here; a CPU
             without AMX stays fp32, AVX512-BF16 ones included). Tensors, parameters, Adam's state,
             the Polyak update, log-densities, logsumexp and losses stay float32: only the products'
             inputs are rounded.
    auto     bf16 for the parts whose learning parity with fp32 was measured (BF16_PARITY), on a CPU
             with AMX; fp32 everywhere else.

The switch is `torch.backends.mkldnn.matmul.fp32_precision` (torch >= 2.9), the oneDNN-only one:
it does not touch CUDA's TF32 flags, as `torch.set_float32_matmul_precision("medium")` would (which
sets the same oneDNN flag and CUDA's). Measured on an Intel Xeon (Sapphire Rapids, AMX), torch
2.13.0, 1 thread: every GEMM form of the step takes bf16 (relative error of a 1024x256x256 product
2.4e-3 against 2.9e-7 in fp32) and runs 2.9-5.6x faster (bench/matmul_precision.py; bench/RESULTS.md,
set S6).
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Optional

import torch

from .errors import CombouError

MATMUL_PRECISIONS = ("highest", "bf16", "auto")
RESOLVED = ("highest", "bf16")

# The parts (trainers) whose learning with bf16 products matched fp32's, and the evidence. `auto` gives
# bf16 to these only, and their artifact keys leave the precision out (the same experiment, faster).
# A part not here runs fp32 under `auto`; under an explicit `bf16` it runs bf16 and its artifacts get
# the precision in their key (pipeline/stages.py). Not here:
#   train_combo  the cpu-profile parity runs (hopper b1, 3 seeds: final 2.40±0.64 bf16, 2.53±0.68 fp32)
#                never learned in either precision, so they cannot show parity; the study-profile runs
#                are the test (results/README.md, "bf16 parity").
#   online SAC   (expert training) no parity run.
BF16_PARITY: dict[str, str] = {
    "train_dynamics": "cpu profile, hopper, seeds 0-2: elite holdout MSE 0.0427±0.0024 (bf16) against "
                      "0.0424±0.0020 (fp32), per seed within 2% (bench/RESULTS.md, 'Learning parity')",
    "train_reward": "same runs: elite holdout MSE 2.25e-4±0.41e-4 against 2.37e-4±0.41e-4",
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


def resolve(setting: str, part: str, device: str | torch.device = "cpu") -> str:
    """`highest` or `bf16`: what `setting` means for `part` ("train_combo", "train_dynamics", ...) on
    `device` on this machine."""
    check_setting(setting)
    if setting == "highest" or torch.device(device).type != "cpu" or not amx_supported():
        return "highest"
    if setting == "auto":
        return "bf16" if part in BF16_PARITY else "highest"
    return "bf16"


def key_entry(setting: str, part: str, device: str | torch.device = "cpu") -> dict[str, str]:
    """What an artifact key of `part` must hold about the precision: nothing where its products are
    fp32 or where bf16's parity is shown (the same experiment, faster), else the precision."""
    resolved = resolve(setting, part, device)
    return {"matmul_precision": resolved} if resolved == "bf16" and part not in BF16_PARITY else {}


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
