"""Shared helpers for the benchmarks: synthetic Hopper-shaped data, machine load, matmul rates.

Only numpy and torch are imported here (bench/d3rlpy_step.py runs in its own venv without combou_core).
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Callable, Sequence

import numpy as np
import torch

OBS_DIM, ACT_DIM = 11, 3  # Hopper


def synthetic_arrays(n: int, seed: int = 0, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> dict[str, np.ndarray]:
    """Hopper-shaped random transitions (float32), no terminals: the step's cost does not depend on values."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    return {
        "obs": obs,
        "act": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rew": rng.standard_normal(n, dtype=np.float32),
        "next_obs": (obs + 0.1 * rng.standard_normal((n, obs_dim), dtype=np.float32)).astype(np.float32),
        "done": np.zeros(n, np.float32),
    }


def cpu_info() -> dict:
    """The CPU's model name (/proc/cpuinfo) and whether it has AMX tiles (torch's probe), as the
    project's manifests record them (combou_core/precision.py)."""
    from combou_core.precision import amx_supported, bf16_kernels, cpu_model

    return {"model": cpu_model(), "amx": amx_supported(), "bf16_kernels": bf16_kernels()}


def load_note() -> str:
    """1-minute load average and the number of CPUs, to tell a quiet machine from a disturbed one."""
    try:
        la = os.getloadavg()[0]
    except OSError:
        la = float("nan")
    return f"load1={la:.2f} on {os.cpu_count()} cpus"


def busy_others() -> int:
    """Processes other than this one using > 10% CPU right now (a rough 'disturbed' signal)."""
    n = 0
    me = os.getpid()
    try:
        import subprocess

        out = subprocess.run(["ps", "-eo", "pid,pcpu"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines()[1:]:
            pid, cpu = line.split()
            if int(pid) != me and float(cpu) > 10:
                n += 1
    except Exception:
        return -1
    return n


# The benchmarks' clock: wall time, or this process's CPU time (`use_clock("cpu")`), which a 1-thread
# benchmark can use on a shared machine: time spent preempted by other processes is not counted.
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter


def use_clock(name: str) -> None:
    global clock
    clock = CLOCKS[name]


def time_calls(fn: Callable[[], object], reps: int) -> float:
    """Seconds per call of fn, over reps calls."""
    t0 = clock()
    for _ in range(reps):
        fn()
    return (clock() - t0) / reps


# --- GEMM set of a training step: every matmul the step runs, by shape ------------------------------
# Each entry: (label, kind, E, M, K, N, count) meaning `count` matmuls of (M x K) @ (K x N), batched over
# E (kind "bmm") or not ("mm"). The layouts follow what autograd runs for a linear layer y = x W + b:
# forward x @ W, grad-input g @ W^T, grad-weight x^T @ g.

def linear_gemms(tag: str, dims: Sequence[int], rows: int, E: int, *, fwd: bool = True, grad_w: bool = False,
                 grad_in: bool = False, grad_in_first: bool = False) -> list[tuple]:
    """GEMMs of an MLP pass over `rows` rows: forward, and backward to the weights and/or the inputs.
    grad_in covers layers 2..L (the first layer's input grad only with grad_in_first)."""
    out = []
    kind = "bmm" if E > 1 else "mm"
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        if fwd:
            out.append((f"{tag}.fwd", kind, E, rows, a, b, "nn"))
        if grad_w:
            out.append((f"{tag}.dW", kind, E, a, rows, b, "tn"))
        if grad_in and (i > 0 or grad_in_first):
            out.append((f"{tag}.dx", kind, E, rows, b, a, "nt"))
    return out


def gemm_flops(g: tuple) -> int:
    _, _, E, M, K, N, _ = g
    return 2 * E * M * K * N


class GemmTimer:
    """Times each distinct GEMM shape of a step with torch.mm / torch.bmm in the step's layouts."""

    def __init__(self, gemms: list[tuple], min_time: float = 0.02):
        self.shapes: dict[tuple, int] = {}
        for g in gemms:
            key = g[1:]
            self.shapes[key] = self.shapes.get(key, 0) + 1
        self.min_time = min_time
        self.ops = {}
        for key in self.shapes:
            kind, E, M, K, N, layout = key
            self.ops[key] = self._make(kind, E, M, K, N, layout)
        self.reps = {}
        for key, op in self.ops.items():  # calibrate reps once
            op()
            t = time_calls(op, 3)
            self.reps[key] = max(3, int(self.min_time / max(t, 1e-6)))

    @staticmethod
    def _make(kind, E, M, K, N, layout):
        g = torch.Generator().manual_seed(0)
        if kind == "bmm":
            if layout == "nn":
                a, b = torch.randn(E, M, K, generator=g), torch.randn(E, K, N, generator=g)
            elif layout == "tn":  # x^T @ g: x stored (E, K, M)
                a, b = torch.randn(E, K, M, generator=g).transpose(1, 2), torch.randn(E, K, N, generator=g)
            else:  # "nt": g @ W^T, W stored (E, N, K)
                a, b = torch.randn(E, M, K, generator=g), torch.randn(E, N, K, generator=g).transpose(1, 2)
            out = torch.empty(E, M, N)
            return lambda: torch.bmm(a, b, out=out)
        if layout == "nn":  # nn.Linear forward x @ W^T, W stored (N, K)
            a, b = torch.randn(M, K, generator=g), torch.randn(N, K, generator=g).t()
        elif layout == "tn":  # grad-weight g^T @ x: g stored (K, M)
            a, b = torch.randn(K, M, generator=g).t(), torch.randn(K, N, generator=g)
        else:  # grad-input g @ W, W stored (K, N)
            a, b = torch.randn(M, K, generator=g), torch.randn(K, N, generator=g)
        out = torch.empty(M, N)
        return lambda: torch.mm(a, b, out=out)

    def measure(self) -> dict:
        """Seconds of all the step's GEMMs (the FLOP floor's time), the FLOPs, and the per-shape rates."""
        total_t, total_f, per = 0.0, 0, {}
        for key, count in self.shapes.items():
            kind, E, M, K, N, layout = key
            t = time_calls(self.ops[key], self.reps[key])
            f = 2 * E * M * K * N
            total_t += count * t
            total_f += count * f
            per[f"{kind}{'' if E == 1 else E}x{M}x{K}x{N}.{layout}"] = f / t / 1e9
        return {"floor_s": total_t, "flops": total_f, "gflops": total_f / total_t / 1e9, "per_shape_gflops": per}


def big_mm_gflops(n: int = 1024, reps: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    torch.mm(a, b, out=out)
    t = time_calls(lambda: torch.mm(a, b, out=out), reps)
    return 2 * n ** 3 / t / 1e9


def median(xs):
    return statistics.median(xs) if xs else float("nan")
