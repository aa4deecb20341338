"""Which GEMMs of a training step `run.matmul_precision = "bf16"` reaches, how fast, and how exact.

For every GEMM form the step uses (nn.Linear's addmm, mm, bmm and its `out=` form, baddbmm, the
critics' in-place transposed baddbmm_, and the hand-written critic pass itself), at the shapes of the
paper-size critic (2 members, 1024-row chunks, 256 wide): GFLOP/s and the relative error of the
result against float64, under each oneDNN setting (combou_core/precision.py), on 1 thread. Beside
them, the plain GEMMs with operands stored as torch.bfloat16 (bf16 in, bf16 out): what a bf16 product
costs where oneDNN's float32 `bf16` path keeps fp32 products (AMD Zen 5), and what it loses, as torch's
CPU GEMMs have no bf16-in, float32-out form (`aten::bmm.dtype` exists for CUDA only).

    .venv/bin/python bench/matmul_precision.py [--clock cpu]
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))


def cases(operands=None):
    """name -> (fn returning the float32 result, its float64 reference, FLOPs). `operands` casts the
    inputs once, outside the timing (e.g. to torch.bfloat16), the references staying float64."""
    import torch
    from torch.nn import functional as F

    g = torch.Generator().manual_seed(0)
    E, N, H = 2, 1024, 256
    x, w, b = torch.randn(N, H, generator=g), torch.randn(H, H, generator=g), torch.randn(H, generator=g)
    xb, wb, bb = torch.randn(E, N, H, generator=g), torch.randn(E, H, H, generator=g), torch.randn(E, 1, H, generator=g)
    gb = torch.randn(E, N, H, generator=g)
    d = {k: v.double() for k, v in dict(x=x, w=w, b=b, xb=xb, wb=wb, bb=bb, gb=gb).items()}
    if operands is not None:
        x, w, b, xb, wb, bb, gb = (t.to(operands) for t in (x, w, b, xb, wb, bb, gb))
    out, acc = torch.empty_like(xb), torch.zeros_like(wb)
    f2, f3 = 2 * N * H * H, 2 * E * N * H * H
    return {
        "mm 1024x256x256": (lambda: torch.mm(x, w), d["x"] @ d["w"], f2),
        "linear (addmm) 1024x256x256": (lambda: F.linear(x, w.t(), b), d["x"] @ d["w"] + d["b"], f2),
        "bmm 2x1024x256x256": (lambda: torch.bmm(xb, wb), d["xb"] @ d["wb"], f3),
        "bmm out= 2x1024x256x256": (lambda: torch.bmm(xb, wb, out=out), d["xb"] @ d["wb"], f3),
        "baddbmm 2x1024x256x256": (lambda: torch.baddbmm(bb, xb, wb), d["bb"] + d["xb"] @ d["wb"], f3),
        "bmm grad-input (g Wᵀ)": (lambda: torch.bmm(gb, wb.transpose(1, 2)), d["gb"] @ d["wb"].transpose(1, 2), f3),
        "baddbmm_ grad-weight (xᵀg, in place)": (lambda: acc.zero_().baddbmm_(xb.transpose(1, 2), gb),
                                                  d["xb"].transpose(1, 2) @ d["gb"], f3),
    }


# The plain products, measured again with bf16 operands (bf16 in, bf16 out).
BF16_TENSOR_CASES = ("mm 1024x256x256", "bmm 2x1024x256x256", "bmm grad-input (g Wᵀ)")


def measure(fn, ref, flops: float, min_time: float) -> dict:
    """GFLOP/s (best of 3 timings of ~`min_time` s each), relative error against `ref`, ms a call."""
    import benchlib

    y = fn()
    reps = max(3, int(min_time / max(benchlib.time_calls(fn, 3), 1e-6)))
    t = min(benchlib.time_calls(fn, reps) for _ in range(3))
    err = float((y.double() - ref).norm() / ref.norm())
    return {"gflops": flops / t / 1e9, "rel_err": err, "ms": 1e3 * t}


def critic_case():
    """The hand-written critic ensemble's forward (fp32 vs float64 weights)."""
    import torch

    from combou_core.nets import CriticEnsemble

    torch.manual_seed(0)
    c32 = CriticEnsemble(11, 3, (256, 256, 256), ensemble=2)
    c64 = CriticEnsemble(11, 3, (256, 256, 256), ensemble=2).double()
    c64.load_state_dict(c32.state_dict())
    obs, act = torch.randn(4096, 11), torch.randn(4096, 3)
    with torch.no_grad():
        ref = c64(obs.double(), act.double())
    flops = 2 * 2 * 4096 * (14 * 256 + 2 * 256 * 256 + 256)

    def fn():
        with torch.no_grad():
            return c32(obs, act)
    return fn, ref, flops


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clock", choices=("wall", "cpu"), default="cpu")
    p.add_argument("--min-time", type=float, default=0.2, help="seconds per measurement")
    args = p.parse_args()
    import torch

    import benchlib
    from combou_core.allocator import keep_freed_memory
    from combou_core.precision import matmul_precision

    torch.set_num_threads(1)
    keep_freed_memory("cpu")  # as the trainers do: fresh activations otherwise page-fault back in
    benchlib.use_clock(args.clock)
    cpu = benchlib.cpu_info()
    all_cases = {**cases(), "critic ensemble forward, 4096 rows, 3x256": critic_case()}
    res: dict = {}
    for prec in ("highest", "bf16"):
        with matmul_precision(prec):
            for name, (fn, ref, flops) in all_cases.items():
                res.setdefault(name, {})[prec] = measure(fn, ref, flops, args.min_time)
    print(f"1 thread, {args.clock} clock, torch {torch.__version__}, CPU {cpu['model']} (AMX {cpu['amx']}); "
          f"bf16 = torch.backends.mkldnn.matmul.fp32_precision 'bf16'")
    print(f"{'GEMM':42} {'fp32 GF/s':>9} {'rel err':>8} {'bf16 GF/s':>9} {'rel err':>8} {'speed-up':>8}")
    for name, r in res.items():
        h, b = r["highest"], r["bf16"]
        print(f"{name:42} {h['gflops']:9.1f} {h['rel_err']:8.1e} {b['gflops']:9.1f} {b['rel_err']:8.1e} "
              f"{b['gflops'] / h['gflops']:7.2f}x")
    bf16_operands = cases(torch.bfloat16)
    tensors = {name: measure(*bf16_operands[name], args.min_time) for name in BF16_TENSOR_CASES}
    print("operands stored as torch.bfloat16 (bf16 in, bf16 out), against the float32 `bf16` setting above:")
    for name, r in tensors.items():
        b = res[name]["bf16"]
        print(f"{name:42} {r['gflops']:9.1f} {r['rel_err']:8.1e}  {r['gflops'] / b['gflops']:5.2f}x the float32 bf16 setting")
    print(json.dumps({"cpu": cpu, "clock": args.clock, "torch": torch.__version__, "threads": 1, "ops": res,
                      "bf16_tensors": tensors}))


if __name__ == "__main__":
    main()
