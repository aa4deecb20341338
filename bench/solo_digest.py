"""A short solo COMBO run's history and checkpoint, as digests, to compare two checkouts bit for bit
(a change that must leave solo runs exactly as they were: their random stream, losses and checkpoint
format, so that runs in progress resume after it).

    git archive <commit> combou_core tests | tar -x -C /tmp/base
    PYTHONPATH=/tmp/base .venv/bin/python bench/solo_digest.py /tmp/base > base.json
    PYTHONPATH=$PWD .venv/bin/python bench/solo_digest.py $PWD > new.json && cmp base.json new.json

Pendulum data and models as the core tests make them (tests/combou_core/core_testlib.py), seed 5, 3
epochs of 20 steps with rollouts, an evaluation and a checkpoint each epoch; one thread. The last
line printed is one JSON object: the history (timings left out) and, per checkpoint entry, each
tensor's sha256 prefix, shape and strides.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path


def digest(obj):
    import torch

    if isinstance(obj, torch.Tensor):
        return f"{hashlib.sha256(obj.cpu().numpy().tobytes()).hexdigest()[:16]} {tuple(obj.shape)} {obj.stride()}"
    if isinstance(obj, dict):
        return {str(k): digest(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [digest(v) for v in obj]
    return repr(obj)


def main() -> None:
    root = Path(sys.argv[1]).resolve()
    sys.path[:0] = [str(root), str(root / "tests" / "combou_core")]
    import torch

    torch.set_num_threads(1)
    import combou_core

    assert Path(combou_core.__file__).resolve().is_relative_to(root), combou_core.__file__
    from core_testlib import PENDULUM, collect_pd_episodes, tiny_combo_config, train_pendulum_models, without_timings

    from combou_core.buffers import TransitionBuffer
    from combou_core.checkpoint import safe_load
    from combou_core.combo import ComboData, ComboTrainer
    from combou_core.envs import termination_fn
    from combou_core.variants import VARIANTS

    arrays, _ = collect_pd_episodes()
    L = TransitionBuffer.from_arrays(arrays["obs"], arrays["act"], arrays["next_obs"], arrays["done"], arrays["rew"])
    torch.manual_seed(0)
    dyn, rew = train_pendulum_models(L)
    data = ComboData(L, None, dyn, rew, termination_fn(PENDULUM), (-3.0,), (3.0,))
    with tempfile.TemporaryDirectory() as d:
        ckpt = Path(d) / "combo.pt"
        tr = ComboTrainer(data, tiny_combo_config(epochs=3, checkpoint_every=1), VARIANTS["b1"], PENDULUM, seed=5,
                          checkpoint=ckpt)
        history = without_timings(list(tr.run()))
        st = safe_load(ckpt)
    st["history"] = without_timings(json.loads(st["history"]))
    print(json.dumps({"history": history, "checkpoint": digest(st)}, sort_keys=True))


if __name__ == "__main__":
    main()
