"""Cross-checks of the study (results/): behaviour cloning and d3rlpy 1.1.1's COMBO on a study's L/U split.

    # once (~3 min): bench/.venv-d3rlpy with d3rlpy 1.1.1 (a benchmark tool, never a project dependency)
    bash bench/setup_d3rlpy.sh
    # the full cross-check: BC (MSE) and d3rlpy COMBO b1 + uds, hopper and walker2d, seeds 0 1, 100k steps
    COMBOU_HOME=~/combou-study/home OMP_NUM_THREADS=1 .venv/bin/python bench/crosscheck.py all \
        --env hopper walker2d --seeds 0 1 --steps 100000 --out results/crosscheck.csv

`all --steps N` gives BC and COMBO the same gradient-step budget (`bc` alone defaults to 20000). Each
env's split must exist in the store (walker2d's appears once a study run of walker2d has passed its
split stage; `--make-split` computes it: 10k expert + 1M random transitions). Rough cost on this
2-core machine with another job running: d3rlpy COMBO ~16-20 s per 1000 steps (one 10k x horizon
rollout per 1000 steps included), its dynamics ~45 ms per minibatch (the default 9760 ~ 7-8 min), BC
~2-5 s per 1000 steps; a 1.01M-row UDS dataset takes ~1.5 GB in d3rlpy's worker.

Runs in the project's venv. Subcommands:
  bc       behaviour cloning on L (the pipeline's `bc` variant, `combou grid --variants bc`, trains
           the same actor with the same loss, `combou_core.bc.bc_loss`, at the profile's budget; this
           subcommand stays for the rows of results/crosscheck.csv): the project's `TanhGaussianActor`
           (--hidden, default 256 256), loss
           MSE between its deterministic action tanh(mu)*scale+bias and L's action (--loss mse,
           default) or the negative log-likelihood of L's action under the tanh-squashed Gaussian
           (--loss nll), Adam lr 1e-3, batch 256, --steps minibatches (default 20000). The loss is
           printed (stderr) ten times over training and its first/last tenth's means are recorded.
  d3rlpy   d3rlpy 1.1.1's ProbabilisticEnsembleDynamics + COMBO for --variants b1 (L only) and uds
           (L ∪ U, reward 0 on U), via bench/d3rlpy_combo.py run with bench/.venv-d3rlpy/bin/python,
           with the profile's settings where d3rlpy has them (that script's docstring lists the
           mapping and the known differences: no elites, no termination function in rollouts,
           conservative_weight never applied, UDS draws its real rows uniformly from L∪U, ...).
           Its saved greedy TorchScript policy is evaluated here.
  all      bc, then d3rlpy.

Data: by default the `split` artifact that the project's planner gives for `--profile` (default
study) and each `--env`, in the store at COMBOU_HOME (or --home):
`plan_run(cfg, env, VARIANTS["v2"], 0, store)["split"].key` -> artifacts/split/<key>/{L,U}.h5. The
store is only read (--make-split computes a missing split, and its datasets, with the project's own
stages; it writes to the store). `--split-dir DIR` uses any split artifact directory instead.

Evaluation: `combou_core.evaluation.evaluate(policy, env_id, --eval-episodes, seed=1_000_000 + seed)`,
the seeds the project's evaluate stage uses, deterministic (greedy) actions.

Output: one JSON line per (method, variant, seed) on stdout, and a row appended to --out (CSV,
default results/crosscheck.csv) with columns CSV_COLUMNS: method (bc_mse, bc_nll, d3rlpy_combo), env,
variant (L for BC; b1, uds for d3rlpy), seed, steps (gradient steps), return, normalized_score (means
over the evaluation episodes), seconds (training wall time: dynamics + policy, without data loading and
evaluation), then stds, episode length, timings (d3rlpy: dyn_seconds for the dynamics, train_seconds
for COMBO, rollouts included), loss_first/loss_last (the mean loss over the first and the last tenth of
training: BC's loss; for d3rlpy the dynamics model's loss, a check that it trained; COMBO's per-epoch
losses are in the JSON line's `history`), settings (JSON). `load1` is the 1-minute load average
at the end of the row: timings taken beside other jobs are not speed measurements.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
WORKER = HERE / "d3rlpy_combo.py"
D3RLPY_PY = Path(os.environ.get("D3RLPY_VENV", HERE / ".venv-d3rlpy")) / "bin" / "python"
D3RLPY_VARIANTS = ("b1", "uds")
CSV_COLUMNS = ["method", "env", "variant", "seed", "steps", "return", "normalized_score", "seconds",
               "return_std", "normalized_score_std", "eval_episodes", "eval_length", "train_seconds",
               "dyn_steps", "dyn_seconds", "eval_seconds", "loss_first", "loss_last", "profile", "split",
               "load1", "finished", "settings", "policy"]


class CrossCheckError(Exception):
    pass


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


# --- data -------------------------------------------------------------------------------------------
def locate_split(env: str, profile: str, overrides: list[str], home: str | None, make: bool) -> Path:
    """The study's split artifact directory for `env` (read-only unless `make`)."""
    from combou_core.variants import VARIANTS
    from pipeline.config import load_config
    from pipeline.plan import plan_run
    from pipeline.store import ArtifactStore

    cfg = load_config(profile, overrides=tuple(overrides))
    store = ArtifactStore(Path(home).expanduser() if home else None)
    # v2's (UDS) split: L and U. b1's holds L alone (it reads no U), the same L as v2's.
    call = plan_run(cfg, env, VARIANTS["v2"], 0, store)["split"]
    d = store.entry_dir("split", call.key)
    if not _complete(d) and make:
        from pipeline.runner import run_plan
        from pipeline.stages import StageContext

        log(f"computing split {call.key} for {env} ({profile}) in {store.root} ...")
        run_plan([call], StageContext(store, threads=1, progress=True))
    if not _complete(d):
        raise CrossCheckError(f"no complete split artifact for {env} ({profile} profile) at {d}: run the pipeline "
                              f"up to its split stage, pass --make-split, or point --split-dir at one")
    return d


def _complete(d: Path) -> bool:
    """Manifest written (it is written last) and L.h5/U.h5 of the sizes it records."""
    m = d / "manifest.json"
    if not m.exists():
        return False
    files = json.loads(m.read_text()).get("files", {})
    return all((d / n).exists() and (d / n).stat().st_size == files.get(n, {}).get("size") for n in ("L.h5", "U.h5"))


def env_config(profile: str, overrides: list[str], env: str):
    from combou_core.envs import resolve_env_id, short_name
    from pipeline.config import load_config

    return load_config(profile, overrides=tuple(overrides)).for_env(short_name(resolve_env_id(env)))


# --- evaluation -------------------------------------------------------------------------------------
class ScriptedPolicy:
    """A d3rlpy `save_policy` TorchScript (obs -> greedy action) with the two things `evaluate` calls."""

    def __init__(self, path: str):
        import torch

        self.fn = torch.jit.load(path, map_location="cpu")
        self._device_probe = torch.zeros(1)

    def parameters(self):
        return iter([self._device_probe])

    def act(self, obs, deterministic: bool = True):
        import torch

        if not deterministic:
            raise ValueError("a saved d3rlpy policy is greedy only")
        with torch.no_grad():
            return self.fn(obs)


def run_eval(policy, env_id: str, episodes: int, seed: int) -> tuple[dict, float]:
    from combou_core.evaluation import evaluate

    t0 = time.time()
    m = evaluate(policy, env_id, episodes, seed=1_000_000 + seed)
    return m, time.time() - t0


# --- behaviour cloning ------------------------------------------------------------------------------
def bc_loss_fn(actor, kind: str):
    """The pipeline's BC loss (`combou_core.bc.bc_loss`, variant `bc`), so this cross-check and the
    `bc` rows of a grid clone with the same objective."""
    from combou_core.bc import bc_loss

    return lambda obs, act: bc_loss(actor, obs, act, kind)


def run_bc(split_dir: Path, env: str, seed: int, args) -> dict:
    import numpy as np
    import torch

    from combou_core.envs import env_spec
    from combou_core.nets import TanhGaussianActor
    from pipeline.dataset import read_dataset

    L = read_dataset(split_dir / "L.h5")
    spec = env_spec(L.env_id)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    actor = TanhGaussianActor(spec.obs_dim, spec.act_dim, args.hidden, spec.action_low, spec.action_high)
    opt = torch.optim.Adam(actor.parameters(), lr=args.lr)
    loss_fn = bc_loss_fn(actor, args.loss)
    obs, act = torch.as_tensor(L.observations), torch.as_tensor(L.actions)
    every = max(1, args.steps // 10)
    chunk, means = [], []
    t0 = time.time()
    for step in range(1, args.steps + 1):
        idx = torch.as_tensor(rng.integers(0, len(L), args.batch))
        loss = loss_fn(obs[idx], act[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        chunk.append(loss.item())
        if step % every == 0 or step == args.steps:
            means.append(float(np.mean(chunk)))
            log(f"bc_{args.loss} {env} s{seed} step {step}/{args.steps}: loss {means[-1]:.5f}")
            chunk = []
    train_s = time.time() - t0
    with torch.no_grad():
        full = float(loss_fn(obs, act))
    m, eval_s = run_eval(actor.eval(), L.env_id, args.eval_episodes, seed)
    return _row(f"bc_{args.loss}", env, "L", seed, args.steps, m, train_s, eval_s, args, split_dir,
                loss_first=means[0], loss_last=means[-1],
                settings={"hidden": list(args.hidden), "lr": args.lr, "batch": args.batch, "loss": args.loss,
                          "final_loss_on_L": round(full, 6), "loss_curve": [round(x, 6) for x in means]})


# --- d3rlpy COMBO -----------------------------------------------------------------------------------
def worker_command(split_dir: Path, cfg, variant: str, seed: int, out_dir: Path, args) -> list[str]:
    c, sac, r, dyn = cfg.combo, cfg.combo.sac, cfg.combo.rollout, cfg.dynamics
    dyn_steps = args.dyn_steps
    if dyn_steps is None:  # the profile's cap on dynamics training: max_epochs x epoch_size samples
        dyn_steps = max(1, dyn.max_epochs * (dyn.epoch_size or 50_000) // dyn.batch_size)
    spe = min(args.steps_per_epoch or c.steps_per_epoch, args.steps)
    cmd = [str(args.d3rlpy_python), str(WORKER), "--L", str(split_dir / "L.h5")]
    if variant == "uds":
        cmd += ["--U", str(split_dir / "U.h5")]
    ints = lambda xs: ",".join(str(x) for x in xs)  # noqa: E731
    cmd += ["--variant", variant, "--seed", str(seed), "--steps", str(args.steps), "--steps-per-epoch", str(spe),
            "--dyn-steps", str(dyn_steps), "--dyn-ensemble", str(dyn.ensemble_size), "--dyn-hidden", ints(dyn.hidden),
            "--dyn-lr", str(dyn.lr), "--dyn-batch", str(dyn.batch_size),
            "--actor-hidden", ints(sac.actor_hidden), "--critic-hidden", ints(sac.critic_hidden),
            "--batch", str(sac.batch_size), "--n-action-samples", str(c.num_repeat),
            "--rollout-horizon", str(r.horizon), "--rollout-interval", str(r.every),
            "--rollout-batch-size", str(r.start_states),
            "--generated-maxlen", str(r.start_states * r.horizon * r.retain),
            "--real-ratio", "0.5", "--actor-lr", str(sac.actor_lr), "--critic-lr", str(sac.critic_lr),
            "--temp-lr", str(sac.alpha_lr if sac.auto_alpha else 0.0), "--initial-temperature", str(sac.init_alpha),
            "--gamma", str(sac.gamma), "--tau", str(sac.tau), "--conservative-weight", str(c.cql_weight),
            "--threads", str(args.threads), "--out-dir", str(out_dir)]
    if not sac.deterministic_backup:
        cmd.append("--soft-q-backup")
    return cmd


def run_d3rlpy(split_dir: Path, env: str, variant: str, seed: int, cfg, args) -> dict:
    out_dir = Path(args.work_dir) / env / variant / f"s{seed}"
    cmd = worker_command(split_dir, cfg, variant, seed, out_dir, args)
    log("$ " + shlex.join(cmd))
    wenv = dict(os.environ, OMP_NUM_THREADS=str(args.threads), PYTHONWARNINGS="ignore")
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=wenv, cwd=ROOT)  # stderr: live progress
    if proc.returncode:
        raise CrossCheckError(f"d3rlpy worker failed (exit {proc.returncode}) for {env}/{variant}/s{seed}")
    w = json.loads(proc.stdout.strip().splitlines()[-1])
    if not w["policy_matches_predict"]:
        raise CrossCheckError(f"{w['policy']}: the saved TorchScript policy disagrees with COMBO.predict")
    from combou_core.envs import resolve_env_id

    m, eval_s = run_eval(ScriptedPolicy(w["policy"]), w["env_id"] or resolve_env_id(env), args.eval_episodes, seed)
    settings = dict(w["settings"], d3rlpy=w["d3rlpy"], transitions=w["transitions"],
                    generated_maxlen=w["generated_maxlen"], critic_loss_last=w["critic_loss_last"],
                    actor_loss_last=w["actor_loss_last"], temp_last=w["temp_last"])
    return _row("d3rlpy_combo", env, variant, seed, w["steps"], m, w["dyn_seconds"] + w["combo_seconds"], eval_s,
                args, split_dir, loss_first=w["dyn_loss_first"], loss_last=w["dyn_loss_last"], settings=settings,
                dyn_steps=w["dyn_steps"], dyn_seconds=w["dyn_seconds"], train_seconds=w["combo_seconds"],
                policy=w["policy"], history=w["history"])


# --- output -----------------------------------------------------------------------------------------
def _row(method, env, variant, seed, steps, m, seconds, eval_s, args, split_dir, loss_first, loss_last, settings,
         dyn_steps=0, dyn_seconds=0.0, train_seconds=None, policy="", history=None) -> dict:
    row = {"method": method, "env": env, "variant": variant, "seed": seed, "steps": steps,
           "return": round(m["eval/return"], 3),
           "normalized_score": round(m.get("eval/normalized_score", float("nan")), 3),
           "seconds": round(seconds, 2), "return_std": round(m["eval/return_std"], 3),
           "normalized_score_std": round(m.get("eval/normalized_score_std", float("nan")), 3),
           "eval_episodes": args.eval_episodes, "eval_length": m["eval/length"],
           "train_seconds": round(seconds - dyn_seconds if train_seconds is None else train_seconds, 2),
           "dyn_steps": dyn_steps, "dyn_seconds": round(dyn_seconds, 2), "eval_seconds": round(eval_s, 2),
           "loss_first": round(loss_first, 6), "loss_last": round(loss_last, 6), "profile": args.profile,
           "split": str(split_dir), "load1": round(os.getloadavg()[0], 2),
           "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "settings": json.dumps(settings, sort_keys=True),
           "policy": policy}
    out = dict(row)
    if history is not None:
        out["history"] = history  # per-epoch d3rlpy losses: on the JSON line only
    return out


def append_csv(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists() or path.stat().st_size == 0
    if not new:
        with open(path, newline="") as f:
            header = next(csv.reader(f), [])
        if header != CSV_COLUMNS:
            raise CrossCheckError(f"{path} has other columns ({','.join(header[:6])},...): pass another --out")
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def emit(row: dict, out: Path) -> None:
    print(json.dumps(row), flush=True)
    append_csv(out, row)


# --- CLI --------------------------------------------------------------------------------------------
def add_common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data and run")
    g.add_argument("--env", nargs="+", default=["hopper"], help="hopper and/or walker2d (default hopper)")
    g.add_argument("--profile", default="study", help="profile whose split and settings are used (default study)")
    g.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, as `combou --set` (changes the split key if it touches [data])")
    g.add_argument("--home", default=None, help="the artifact store (default: COMBOU_HOME)")
    g.add_argument("--split-dir", default=None, help="a split artifact directory (L.h5, U.h5); one --env only")
    g.add_argument("--make-split", action="store_true", help="compute a missing split with the project's stages")
    g.add_argument("--seeds", type=int, nargs="+", default=[0])
    g.add_argument("--steps", type=int, default=None,
                   help="gradient steps (default: bc 20000, d3rlpy 100000; `all` uses one value for both)")
    g.add_argument("--eval-episodes", type=int, default=10)
    g.add_argument("--threads", type=int, default=1, help="torch threads (1 is steady on a busy machine)")
    g.add_argument("--out", type=Path, default=ROOT / "results" / "crosscheck.csv", help="CSV appended to")


def add_bc(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bc")
    g.add_argument("--hidden", type=int, nargs="+", default=[256, 256], help="BC actor hidden widths")
    g.add_argument("--loss", choices=("mse", "nll"), default="mse")
    g.add_argument("--lr", type=float, default=1e-3)
    g.add_argument("--batch", type=int, default=256)


def add_d3rlpy(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("d3rlpy")
    g.add_argument("--variants", nargs="+", choices=D3RLPY_VARIANTS, default=list(D3RLPY_VARIANTS))
    g.add_argument("--dyn-steps", type=int, default=None,
                   help="dynamics minibatches (default: the profile's cap, max_epochs x epoch_size / batch_size)")
    g.add_argument("--steps-per-epoch", type=int, default=None,
                   help="d3rlpy epoch (default: combo.steps_per_epoch; epoch 1 trains on real data only)")
    g.add_argument("--d3rlpy-python", type=Path, default=D3RLPY_PY)
    g.add_argument("--work-dir", default=str(Path(tempfile.gettempdir()) / "combou-crosscheck"),
                   help="where d3rlpy policies are saved (<work-dir>/<env>/<variant>/s<seed>/policy.pt)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench/crosscheck.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{bc,d3rlpy,all}")
    for name, adders, text in (("bc", (add_bc,), "behaviour cloning on L"),
                               ("d3rlpy", (add_d3rlpy,), "d3rlpy 1.1.1 COMBO, variants b1 and uds"),
                               ("all", (add_bc, add_d3rlpy), "bc, then d3rlpy")):
        sp = sub.add_parser(name, help=text, description=text)
        add_common(sp)
        for add in adders:
            add(sp)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.split_dir and len(args.env) != 1:
            raise CrossCheckError("--split-dir takes one --env")
        if args.cmd in ("d3rlpy", "all") and not args.d3rlpy_python.exists():
            raise CrossCheckError(f"{args.d3rlpy_python} missing: run bash bench/setup_d3rlpy.sh")
        import torch

        torch.set_num_threads(args.threads)
        for env in args.env:
            split_dir = Path(args.split_dir).expanduser() if args.split_dir else \
                locate_split(env, args.profile, args.overrides, args.home, args.make_split)
            for n in ("L.h5", "U.h5"):
                if not (split_dir / n).exists():
                    raise CrossCheckError(f"{split_dir / n} does not exist")
            log(f"{env}: split {split_dir}")
            if args.cmd in ("bc", "all"):
                bc_args = argparse.Namespace(**vars(args))
                bc_args.steps = args.steps or 20_000
                for seed in args.seeds:
                    emit(run_bc(split_dir, env, seed, bc_args), args.out)
            if args.cmd in ("d3rlpy", "all"):
                cfg = env_config(args.profile, args.overrides, env)
                d_args = argparse.Namespace(**vars(args))
                d_args.steps = args.steps or 100_000
                for variant in args.variants:
                    for seed in args.seeds:
                        emit(run_d3rlpy(split_dir, env, variant, seed, cfg, d_args), args.out)
    except CrossCheckError as e:
        print(f"crosscheck: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # the project's own one-line errors (unknown env/profile, malformed file)
        from combou_core.errors import CombouError

        if isinstance(e, CombouError):
            print(f"crosscheck: {e}", file=sys.stderr)
            return 2
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
