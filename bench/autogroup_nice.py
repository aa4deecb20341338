"""Does `nice` give a background job's CPU to other work on this machine?

With the kernel's autogroup scheduling (/proc/sys/kernel/sched_autogroup_enabled = 1), CPU is first
shared between sessions, and a process's nice value orders it only within its own session. So a study
started with `setsid nohup nice -n 10 ...` competes as an equal with a test suite in another session.
This pins two busy loops, each in a session of its own, to one core and prints the CPU time each got:
first with the background one niced only, then with the group of its session niced as well (what
results/run_study.sh does for a detached study).

    python bench/autogroup_nice.py [--seconds 6]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import psutil

NICE = 19


def spin(group_nice: int | None, nice: int) -> subprocess.Popen:
    """A busy loop on core 0, in a new session (so a new autogroup), niced, its group niced if asked."""
    prefix = f"echo {group_nice} > /proc/self/autogroup; " if group_nice is not None else ""
    loop = f"exec nice -n {nice} taskset -c 0 {sys.executable} -c 'while True: pass'"
    return subprocess.Popen(["bash", "-c", prefix + loop], start_new_session=True)


def cpu_seconds(proc: subprocess.Popen) -> float:
    times = psutil.Process(proc.pid).cpu_times()  # the loop itself: bash and nice exec into it
    return times.user + times.system


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    args = parser.parse_args()
    enabled = Path("/proc/sys/kernel/sched_autogroup_enabled")
    print(f"sched_autogroup_enabled: {enabled.read_text().strip() if enabled.exists() else 'absent'}")
    for label, group_nice in ((f"nice {NICE}", None), (f"nice {NICE} + the group of its session at {NICE}", NICE)):
        background, foreground = spin(group_nice, NICE), spin(None, 0)
        try:
            time.sleep(args.seconds)
            bg, fg = cpu_seconds(background), cpu_seconds(foreground)
        finally:
            for proc in (background, foreground):
                proc.kill()
                proc.wait()
        print(f"{label:>36}: background {bg:5.2f} s, foreground {fg:5.2f} s of CPU in {args.seconds:.0f} s "
              f"(foreground's share {fg / (bg + fg):.0%})")


if __name__ == "__main__":
    main()
