"""d3rlpy 1.1.1's COMBO on a COMBOU split (L.h5, U.h5): the worker behind `bench/crosscheck.py d3rlpy`.

Runs in bench/.venv-d3rlpy (bash bench/setup_d3rlpy.sh), never in the project's venv; it imports
nothing from the project (reads the HDF5 files with h5py). crosscheck.py builds its command line from
the study profile; standalone, e.g.:

    OMP_NUM_THREADS=1 bench/.venv-d3rlpy/bin/python bench/d3rlpy_combo.py \
        --L SPLIT/L.h5 [--U SPLIT/U.h5] --variant b1 --seed 0 --steps 100000 --dyn-steps 10000 \
        --out-dir /tmp/combou-crosscheck/hopper/b1/s0

What it does:
  1. Reads L (and U for `uds`): observations, actions, rewards (U has none: 0 is used, UDS),
     terminals, timeouts. Builds one `d3rlpy.dataset.MDPDataset` with terminals = terminals and
     episode_terminals = terminals | timeouts, with the last row of L and of U ending an episode.
     Checks that inside every episode next_observations[i] == observations[i + 1] (d3rlpy 1.x has no
     next_observations array: it takes row i + 1 as the next state).
  2. Trains `d3rlpy.dynamics.ProbabilisticEnsembleDynamics` (n_ensembles, hidden widths with Swish,
     lr and batch from the project's [dynamics] settings; d3rlpy's one Adam weight decay, 1e-4,
     instead of the project's per-layer values) for `--dyn-steps`
     minibatches on the same data (L for b1, L∪U for uds).
  3. Trains `d3rlpy.algos.COMBO` for `--steps` gradient steps: actor/critic `VectorEncoderFactory`
     with the project's hidden widths, batch, n_action_samples (= combo.num_repeat), rollout
     horizon/interval/batch size (= combo.rollout.horizon/every/start_states), generated_maxlen
     (= start_states x horizon x retain), real_ratio 0.5, actor/critic/temperature lr, gamma, tau,
     conservative_weight (passed, see below), deterministic backup (soft_q_backup = False unless
     --soft-q-backup).
  4. Saves the greedy policy with `COMBO.save_policy(out_dir/policy.pt)` (TorchScript: obs -> tanh of
     the Gaussian mean; no scalers are used, Hopper/Walker2d actions are in [-1, 1]) and prints one
     JSON line (the last line) with the policy path, timings and the losses per epoch.

Known differences from the project's COMBO (this is a cross-check, not a reimplementation):
  * `conservative_weight` is NEVER applied: d3rlpy 1.1.1's COMBOImpl._compute_conservative_loss
    overrides CQL's and returns the bare (logsumexp - data Q) without `self._conservative_weight`
    (and without CQL's alpha): the weight is always 1, whatever is passed (5.0 here).
  * No elites: every rollout row uses a uniformly drawn member of all n_ensembles; and each member's
    prediction is a sample from its Gaussian (rsample), as in MOPO. The dynamics net is d3rlpy's: one
    shared weight decay, spectral norm on the hidden layers and the mean head, random 0/1 masks per
    sample instead of bootstrap resamples, no holdout/early stopping, no input standardization, a
    fixed number of minibatches (`--dyn-steps`).
  * No termination function: model rollouts never end early (every generated transition has
    terminal = 0), so a hopper model that falls over keeps going.
  * UDS draws its real rows uniformly from L∪U (d3rlpy has one real dataset): with 10k L and 1M U,
    ~1% of the real half is labeled, against the project's ½ L, ¼ U, ¼ model; the dynamics/reward
    model also trains on L∪U uniformly (the project upsamples L to half of each dynamics batch) and
    rollouts start from L∪U uniformly.
  * The conservative term pushes Q down on the generated half of the batch only and up on the real
    half (the project's `push_down_states = "variant"` reading; its default "batch" also pushes down
    at real states). 3 x n_action_samples values per state in the logsumexp, as the project.
  * During the first COMBO epoch (`--steps-per-epoch` steps) every minibatch is 100% real data:
    d3rlpy sets the real/generated split of its iterator in `reset()` at the start of an epoch, and
    the first rollout happens after that reset. COMBO's loss still splits the batch at real_ratio, so
    in epoch 1 the "generated" half is real rows (pushed down, CQL-like). Keep the epoch short
    relative to `--steps`.
  * The last row of every episode that ends without a terminal (a timeout, or the data cut) is
    dropped (d3rlpy has no next state for it); terminal rows get a zero next state (masked anyway).
  * No cosine schedule of the actor lr; the actor's log-std is clamped to [-20, 2] (the project:
    [-5, 2]); no evaluation during training (crosscheck.py evaluates the final greedy policy).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path


def _ints(s: str) -> list[int]:
    return [int(x) for x in s.replace(",", " ").split()]


def read_split_file(path: str, rewards_zero: bool = False):
    import h5py
    import numpy as np

    with h5py.File(path, "r") as f:
        a = {k: f[k][:] for k in ("observations", "actions", "next_observations", "terminals", "timeouts")}
        if "rewards" in f and not rewards_zero:
            a["rewards"] = f["rewards"][:].astype(np.float32)
        elif rewards_zero:
            a["rewards"] = np.zeros(len(a["observations"]), np.float32)
        else:
            raise SystemExit(f"{path}: no rewards (an unlabeled file cannot be used as L)")
        a["env_id"] = str(f.attrs.get("env_id", ""))
    a["terminals"] = a["terminals"].astype(bool)
    a["timeouts"] = a["timeouts"].astype(bool)
    return a


def build_dataset(parts):
    """One MDPDataset from several files' arrays; each file's last row ends an episode."""
    import numpy as np
    from d3rlpy.dataset import MDPDataset

    obs, act, rew, term, ep_end = [], [], [], [], []
    mismatch = 0
    for a in parts:
        end = a["terminals"] | a["timeouts"]
        end[-1] = True
        inside = ~end[:-1]
        # d3rlpy 1.x takes row i+1 as the next state of row i inside an episode: check that holds.
        mismatch += int((~np.all(np.isclose(a["next_observations"][:-1], a["observations"][1:], atol=1e-5), 1)
                         & inside).sum())
        obs.append(a["observations"].astype(np.float32))
        act.append(a["actions"].astype(np.float32))
        rew.append(a["rewards"].astype(np.float32))
        term.append(a["terminals"].astype(np.float32))
        ep_end.append(end.astype(np.float32))
    if mismatch:
        raise SystemExit(f"{mismatch} rows inside episodes whose next_observation is not the next row's "
                         f"observation: d3rlpy 1.x would train on wrong transitions")
    ds = MDPDataset(np.concatenate(obs), np.concatenate(act), np.concatenate(rew), np.concatenate(term),
                    episode_terminals=np.concatenate(ep_end))
    return ds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--L", required=True, help="labeled split file (L.h5)")
    p.add_argument("--U", default=None, help="unlabeled split file (U.h5): given means UDS (reward 0 on U)")
    p.add_argument("--variant", default=None, help="label only: b1 (L) or uds (L∪U); checked against --U")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=100_000, help="COMBO gradient steps")
    p.add_argument("--steps-per-epoch", type=int, default=1000,
                   help="d3rlpy epoch length (losses are reported per epoch; epoch 1 has no model data)")
    p.add_argument("--dyn-steps", type=int, default=10_000, help="dynamics minibatches")
    p.add_argument("--dyn-ensemble", type=int, default=7)
    p.add_argument("--dyn-hidden", type=_ints, default=[200, 200, 200])
    p.add_argument("--dyn-lr", type=float, default=1e-3)
    p.add_argument("--dyn-batch", type=int, default=256)
    p.add_argument("--dyn-weight-decay", type=float, default=1e-4, help="d3rlpy's default")
    p.add_argument("--actor-hidden", type=_ints, default=[128, 128])
    p.add_argument("--critic-hidden", type=_ints, default=[128, 128])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--n-action-samples", type=int, default=4)
    p.add_argument("--rollout-horizon", type=int, default=5)
    p.add_argument("--rollout-interval", type=int, default=1000)
    p.add_argument("--rollout-batch-size", type=int, default=10_000)
    p.add_argument("--generated-maxlen", type=int, default=None, help="default: rollout batch x horizon x 5")
    p.add_argument("--real-ratio", type=float, default=0.5)
    p.add_argument("--actor-lr", type=float, default=1e-4)
    p.add_argument("--critic-lr", type=float, default=3e-4)
    p.add_argument("--temp-lr", type=float, default=1e-4)
    p.add_argument("--initial-temperature", type=float, default=1.0)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--conservative-weight", type=float, default=5.0, help="passed, but d3rlpy 1.1.1 never applies it")
    p.add_argument("--soft-q-backup", action="store_true",
                   help="entropy term in the TD target (default off: the deterministic backup, as the project)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out-dir", required=True, help="policy.pt and (with --save-model) model.pt go here")
    p.add_argument("--save-model", action="store_true", help="also save d3rlpy's full model (save_model)")
    args = p.parse_args()
    if args.variant is not None:
        want_u = args.variant in ("uds", "v2")
        if want_u != (args.U is not None):
            p.error(f"--variant {args.variant} {'needs' if want_u else 'takes no'} --U")
    if args.steps < args.steps_per_epoch or args.dyn_steps < 1:
        p.error("--steps must be >= --steps-per-epoch (d3rlpy asserts it) and --dyn-steps >= 1")

    warnings.filterwarnings("ignore")
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.models.optimizers import AdamFactory

    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d3rlpy.seed(args.seed)
    t0 = time.time()
    parts = [read_split_file(args.L)]
    if args.U:
        parts.append(read_split_file(args.U, rewards_zero=True))
    dataset = build_dataset(parts)
    episodes = dataset.episodes
    n_transitions = sum(len(e.transitions) for e in episodes)
    load_s = time.time() - t0
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    log(f"data: {len(episodes)} episodes, {n_transitions} transitions ({load_s:.1f} s to build)")

    # --- dynamics --------------------------------------------------------------------------------
    # d3rlpy trains n_steps // n_steps_per_epoch whole epochs: 10 epochs (the loss is logged per epoch),
    # so up to 9 minibatches fewer than asked; the JSON line has the number run.
    dyn_epochs = min(10, args.dyn_steps)
    dyn_epoch = args.dyn_steps // dyn_epochs
    dyn_steps = dyn_epoch * dyn_epochs
    dynamics = d3rlpy.dynamics.ProbabilisticEnsembleDynamics(
        learning_rate=args.dyn_lr, optim_factory=AdamFactory(weight_decay=args.dyn_weight_decay),
        encoder_factory=VectorEncoderFactory(hidden_units=args.dyn_hidden, activation="swish"),
        batch_size=args.dyn_batch, n_ensembles=args.dyn_ensemble)
    t1 = time.time()
    dyn_hist = []
    for epoch, metrics in dynamics.fitter(episodes, n_steps=dyn_steps, n_steps_per_epoch=dyn_epoch,
                                          save_metrics=False, verbose=False, show_progress=False):
        dyn_hist.append(round(float(metrics.get("loss", float("nan"))), 4))
        log(f"dynamics epoch {epoch}: loss {dyn_hist[-1]}")
    dyn_s = time.time() - t1

    # --- COMBO -----------------------------------------------------------------------------------
    spe = args.steps_per_epoch
    steps = (args.steps // spe) * spe
    maxlen = args.generated_maxlen or args.rollout_batch_size * args.rollout_horizon * 5
    combo = d3rlpy.algos.COMBO(
        actor_learning_rate=args.actor_lr, critic_learning_rate=args.critic_lr, temp_learning_rate=args.temp_lr,
        actor_encoder_factory=VectorEncoderFactory(hidden_units=args.actor_hidden),
        critic_encoder_factory=VectorEncoderFactory(hidden_units=args.critic_hidden),
        batch_size=args.batch, gamma=args.gamma, tau=args.tau, n_critics=2,
        initial_temperature=args.initial_temperature, conservative_weight=args.conservative_weight,
        n_action_samples=args.n_action_samples, soft_q_backup=args.soft_q_backup, dynamics=dynamics,
        rollout_interval=args.rollout_interval, rollout_horizon=args.rollout_horizon,
        rollout_batch_size=args.rollout_batch_size, real_ratio=args.real_ratio, generated_maxlen=maxlen)
    t2 = time.time()
    hist = []
    t_epoch = t2
    for epoch, metrics in combo.fitter(episodes, n_steps=steps, n_steps_per_epoch=spe, save_metrics=False,
                                       verbose=False, show_progress=False):
        now = time.time()
        row = {"epoch": epoch, "seconds": round(now - t_epoch, 2)}  # an epoch with a rollout includes it
        t_epoch = now
        row.update({k: round(float(v), 4) for k, v in metrics.items()
                    if k in ("critic_loss", "actor_loss", "temp_loss", "temp")})
        hist.append(row)
        log(f"combo epoch {epoch}: " + " ".join(f"{k} {v}" for k, v in row.items() if k != "epoch"))
    combo_s = time.time() - t2

    policy = out_dir / "policy.pt"
    combo.save_policy(str(policy))
    if args.save_model:
        combo.save_model(str(out_dir / "model.pt"))
    # Greedy action of the saved TorchScript on a few real states, for the caller to cross-check.
    obs = np.asarray(parts[0]["observations"][:4], np.float32)
    probe = torch.jit.load(str(policy))(torch.as_tensor(obs)).detach().numpy()
    ref = combo.predict(obs)
    out = {
        "impl": "d3rlpy", "d3rlpy": d3rlpy.__version__, "torch": torch.__version__,
        "variant": args.variant or ("uds" if args.U else "b1"), "seed": args.seed, "env_id": parts[0]["env_id"],
        "steps": steps, "steps_per_epoch": spe, "dyn_steps": dyn_steps, "transitions": n_transitions,
        "episodes": len(episodes), "policy": str(policy), "load_seconds": round(load_s, 2),
        "dyn_seconds": round(dyn_s, 2), "combo_seconds": round(combo_s, 2),
        "dyn_loss_first": dyn_hist[0], "dyn_loss_last": dyn_hist[-1],
        "critic_loss_last": hist[-1].get("critic_loss"), "actor_loss_last": hist[-1].get("actor_loss"),
        "temp_last": hist[-1].get("temp"), "policy_matches_predict": bool(np.allclose(probe, ref, atol=1e-5)),
        "settings": {k: v for k, v in vars(args).items() if k not in ("L", "U", "out_dir")},
        "generated_maxlen": maxlen, "history": hist, "dyn_history": dyn_hist,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
