"""skimo: SkiMo (Skill-based Model-based RL) as an installable command-line tool.

Importing the package sets ``OMP_WAIT_POLICY=PASSIVE`` when the user has not set it and torch is
not loaded yet: with libgomp's default, torch's idle OpenMP workers spin after every parallel
op, which makes training 5-7x slower beside any other busy process (issue 16); passive workers
sleep instead, at a few per cent of speed on a quiet machine (benchmarks/threads.py).
"""

import os as _os
import sys as _sys

__version__ = "0.1.0.dev0"

#: Environment variable carrying ``--threads`` into ``--jobs`` worker processes.
JOB_THREADS_ENV = "SKIMO_JOB_THREADS"

#: The OpenMP wait policy skimo selects when the user has not chosen one.
DEFAULT_OMP_WAIT_POLICY = "PASSIVE"

if "OMP_WAIT_POLICY" not in _os.environ and "torch" not in _sys.modules:
    _os.environ["OMP_WAIT_POLICY"] = DEFAULT_OMP_WAIT_POLICY
