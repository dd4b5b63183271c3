"""Imported by the experiment's fork server only: everything a simulation worker needs, loaded once.

WHY a module whose import does the work: a fork server's only hook is the list of modules it
imports before it forks (`set_forkserver_preload`). Importing this one there loads the drive-train
kernel's and the compiled law's machine code too (`warm_up`: 0.3–0.6 s of CPU for the first, 0.1 s
for the second), so each forked worker starts with them instead of loading them again.
"""

from __future__ import annotations

import pybullet  # noqa: F401  (imported for the workers that fork from here)

import service.harness.experiment
import service.harness.lockstep  # noqa: F401  (the daemon, the emulator, the controllers: run_one's)
from service.controllers import rbf_kernel
from virtual_bus import drive_kernel

drive_kernel.warm_up()
rbf_kernel.warm_up()
