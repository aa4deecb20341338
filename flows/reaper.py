"""A launch's reaper: the process that ends what a launch started once the launcher is gone, whoever
started it. `flows.lifecycle.stop_on_signals` starts one per `combou grid/run/stage`.

A launcher killed by SIGKILL (an OOM kill, a scheduler's last resort) runs no handler. Most of what it
started notices by itself (process-pool and Dask workers poll their parent, the Prefect API server has
a parent-death signal), but not everything: a local Ray instance's dashboard agent, for one, lingers
~65 s, stuck reporting the death to Ray's GCS, which is gone too. The reaper notes the launcher's
descendants (pid and create time) every WATCH_S; once the launcher has exited without dismissing it,
it takes those and every process whose environment carries the launch's mark (COMBOU_LAUNCH, set by
the launcher before it starts anything, so inherited by all it starts: this also finds what started
after the last look, or left the tree), sends what still runs SIGTERM, then SIGKILL after GRACE_S,
and exits. A launch that ends
normally dismisses it (`done` on its stdin, a pipe from the launcher): what ran is stopped by then.
It runs in a session of its own and ignores SIGINT and SIGTERM: a Ctrl-C at a terminal, or a signal
to the launch's process group, is the launcher's to handle, and a SIGKILL to the group leaves the
reaper to end what runs in other sessions. multiprocessing's resource tracker is left alone: it exits
by itself once the launcher has, after removing what the pool left in /dev/shm.

Run as a script (`python flows/reaper.py LAUNCHER_PID MARK`): it imports psutil and, of the project,
only `flows.procs` (psutil alone), so it starts in a fraction of a second.
"""

from __future__ import annotations

import os
import select
import signal
import sys

import psutil

if __name__ == "__main__":  # a script's path starts with flows/ itself, whose flows.py would shadow the package
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from flows.procs import same_process  # noqa: E402

MARK = "COMBOU_LAUNCH"  # in the environment of every process a launch starts: "pid:create time"
WATCH_S = 0.5
SETTLE_S = 1.0
GRACE_S = 3.0


def _is_resource_tracker(p: psutil.Process) -> bool:
    try:
        return any("multiprocessing.resource_tracker" in a for a in p.cmdline())
    except psutil.Error:
        return True


def watch(pid: int, created: float) -> dict[int, float] | None:
    """Every process seen under the launcher until it exits (pid -> create time), or None once the
    launcher says `done` on stdin. A launcher gone before we looked (killed as we started): {}."""
    seen: dict[int, float] = {}
    me, said, open_ = os.getpid(), b"", True
    while True:
        launcher = same_process(pid, created)
        if launcher is not None:
            try:
                for p in launcher.children(recursive=True):
                    if p.pid != me and p.pid not in seen:
                        try:
                            seen[p.pid] = p.create_time()
                        except psutil.Error:
                            pass
            except psutil.Error:
                pass
        # What the launcher said, read once more after it is gone: it may have said `done` and exited
        # before we ever looked.
        if open_ and select.select([0], [], [], 0 if launcher is None else WATCH_S)[0]:
            chunk = os.read(0, 64)
            said += chunk
            open_ = bool(chunk)  # EOF: the launcher is exiting (or died); watch it go
        if said.startswith(b"done"):
            return None
        if launcher is None:
            return seen
        if not open_:
            select.select([], [], [], WATCH_S)


def marked(mark: str) -> dict[int, float]:
    """The processes (but this one) whose environment carries `mark`: pid -> create time."""
    out: dict[int, float] = {}
    me = os.getpid()
    for p in psutil.process_iter(["create_time"]):
        try:
            if p.pid != me and p.environ().get(MARK) == mark:
                out[p.pid] = p.info["create_time"]
        except psutil.Error:  # gone, or not ours to read
            pass
    return out


def _name(p: psutil.Process) -> str:
    try:
        return " ".join(p.cmdline())[:80] or p.name()
    except psutil.Error:
        return "?"


def reap(seen: dict[int, float]) -> list[str]:
    """SIGTERM what still runs of `seen` after SETTLE_S, SIGKILL what is left after GRACE_S; the
    processes ended ("pid (command line)"). The pause lets what is exiting anyway go first (a process
    the launcher SIGKILLed just before it exited, a worker that polls its parent), so that only real
    leftovers are named."""
    procs = [p for p in (same_process(pid, c) for pid, c in seen.items()) if p is not None and not _is_resource_tracker(p)]
    _, procs = psutil.wait_procs(procs, timeout=SETTLE_S)
    names = {p.pid: _name(p) for p in procs}
    for p in procs:
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(procs, timeout=GRACE_S)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=GRACE_S)
    return [f"{p.pid} ({names.get(p.pid, '?')})" for p in procs]


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        mark = argv[1]
        pid, created = int(argv[0]), float(mark.split(":")[1])
    except (IndexError, ValueError):
        return 2
    seen = watch(pid, created)
    ended = reap({**seen, **marked(mark)}) if seen is not None else []
    if ended:
        os.write(2, f"combou reaper: the launcher (pid {pid}) is gone; ended {len(ended)} process(es) "
                    f"it left: {', '.join(ended)}\n".encode())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
