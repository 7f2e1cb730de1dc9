"""Experiment CLIs (one module per benchmark) and their shared plumbing (`experiments.common`).

Importing this package turns off XLA's CPU fusion emitters unless XLA_FLAGS already says
otherwise (where the installed jaxlib knows the flag; see `experiments.xla_flags`): measured
here, MJX Push-T steps 1.1x (64 worlds) to 3.2x (512 worlds) faster on CPU without them
(docs/pusht.md, REFERENCE.md section 12). The flag only touches the CPU backend and must be
set before JAX starts, hence here.
"""

from experiments.xla_flags import apply_cpu_flags

apply_cpu_flags()
