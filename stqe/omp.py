"""OpenMP's wait policy, chosen before torch loads its OpenMP runtime (issue: two runs at once).

torch's CPU kernels run on an OpenMP thread pool. By default libgomp's idle workers spin for a
while before they sleep. With two training processes on a 2-core machine, each process's
spinning workers take the cores the other needs: two STQE runs side by side went at 0.93 and
0.95 env steps/s each, against 7.11 for one alone (0.26× the aggregate throughput). With
``OMP_WAIT_POLICY=PASSIVE`` idle workers sleep at once, and the same pair ran at 4.33 and 4.48
(1.24×). ``benchmarks/concurrency.py`` measures both cases and a lone run with the policy.

libgomp reads the variable once, when it is loaded, which happens when torch is imported. So
:func:`prefer_passive_wait` runs first thing in ``stqe/__init__.py``. That covers
``stqe train``, ``stqe sweep`` and its workers (they inherit the environment) and
``import stqe`` before ``import torch``. A process that imported torch before stqe keeps the
policy it had. A value the user set is kept, and ``STQE_OMP_PASSIVE=0`` leaves the variable
alone. The policy changes when idle threads sleep, never what they compute: results are
bit-identical with and without it.
"""

from __future__ import annotations

import os
import sys

VAR = "OMP_WAIT_POLICY"
OPT_OUT = "STQE_OMP_PASSIVE"


def prefer_passive_wait() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` for this process and its children unless the user set
    it, ``STQE_OMP_PASSIVE=0`` is given, or torch (and so OpenMP) is already loaded. Returns
    whether the policy in force for torch is passive."""
    if os.environ.get(OPT_OUT) == "0":
        return os.environ.get(VAR, "").upper() == "PASSIVE"
    if "torch" not in sys.modules:
        os.environ.setdefault(VAR, "PASSIVE")
    return os.environ.get(VAR, "").upper() == "PASSIVE"
