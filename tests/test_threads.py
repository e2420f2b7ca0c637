"""The CPU thread policy (tclewm_rl.threads): switched on by the entry points (or an explicit call)
before torch loads OpenMP; never by an import."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, **env) -> str:
    base = {
        k: v
        for k, v in os.environ.items()
        if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "OMP_NUM_THREADS")
    }
    base["PYTHONPATH"] = os.pathsep.join([str(ROOT), base.get("PYTHONPATH", "")])
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**base, **env}, timeout=120
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout.strip() + "\n" + res.stderr


def test_the_policy_sets_a_short_openmp_spin_before_torch_loads():
    from tclewm_rl.threads import SPIN_COUNT

    code = (
        "import os, tclewm_rl\n"
        "print('GOMP_SPINCOUNT' in os.environ)\n"  # the import alone sets nothing
        "from tclewm_rl.threads import use_thread_policy\n"
        "use_thread_policy(); import torch; print(os.environ['GOMP_SPINCOUNT'])\n"
    )
    assert _python(code).splitlines()[:2] == ["False", str(SPIN_COUNT)]
    # the user's own setting wins
    code = "import os\nfrom tclewm_rl.threads import use_thread_policy\nuse_thread_policy()\n"
    assert _python(code + "print(os.environ['GOMP_SPINCOUNT'])", GOMP_SPINCOUNT="7").startswith("7")


def test_an_entry_point_switches_the_policy_on_and_a_library_call_does_not():
    code = (
        "import os, sys\n"
        "from tclewm_rl.cli import run\n"
        "from tclewm_rl.threads import thread_policy_enabled\n"
        "run(lambda argv: print(thread_policy_enabled(), 'GOMP_SPINCOUNT' in os.environ), [])\n"
        "sys.argv = ['x']; run(lambda argv: print(thread_policy_enabled(), 'GOMP_SPINCOUNT' in os.environ))\n"
    )
    assert _python(code).splitlines()[:2] == ["False False", "True True"]


def test_without_the_policy_threads_zero_leaves_torch_alone():
    code = (
        "import torch\n"
        "from tclewm_rl.threads import ThreadGovernor, configure_threads\n"
        "torch.set_num_threads(1)\n"
        "print(configure_threads(0), ThreadGovernor.for_run(0).enabled, configure_threads(2))\n"
    )
    assert _python(code).splitlines()[0] == "1 False 2"


def test_torch_imported_first_keeps_libgomp_default_and_warns_once():
    code = (
        "import os, torch, tclewm_rl\n"
        "from tclewm_rl.threads import configure_threads, use_thread_policy\n"
        "use_thread_policy()\n"
        "print('GOMP_SPINCOUNT' in os.environ)\n"
        "configure_threads(2); configure_threads(2)\n"
    )
    out = _python(code)
    assert out.splitlines()[0] == "False"
    assert out.count("torch was imported before tclewm_rl.threads.use_thread_policy()") == 1


def test_threads_follow_the_affinity_mask():
    code = (
        "import os, tclewm_rl, torch\n"
        "os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})\n"
        "from tclewm_rl.threads import configure_threads, use_thread_policy\n"
        "use_thread_policy()\n"
        "print(configure_threads(0), configure_threads(3))\n"
    )
    assert _python(code).splitlines()[0] == "1 3"


def test_governor_drops_to_one_thread_beside_a_busy_process():
    # A neighbour spinning one core of this process's CPUs leaves 1 free: the governor follows.
    code = (
        "import os, subprocess, sys, time, tclewm_rl, torch\n"
        "from tclewm_rl.threads import ThreadGovernor, available_cpus, use_thread_policy\n"
        "use_thread_policy()\n"
        "n = available_cpus()\n"
        "torch.set_num_threads(n)\n"
        "g = ThreadGovernor(interval_s=0.5)\n"
        "nb = subprocess.Popen([sys.executable, '-c', 'while True: pass'])\n"
        "time.sleep(0.6)\n"
        "try:\n"
        "    g.poll()\n"
        "finally:\n"
        "    nb.kill()\n"
        "print(n, torch.get_num_threads())\n"
    )
    n, got = map(int, _python(code).split()[:2])
    assert got <= max(1, n - 1)
