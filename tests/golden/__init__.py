"""The golden test's fingerprints: short runs through the pipeline, checked in as JSON.

    python -m tests.golden               # compare fresh runs with the checked-in fingerprints
    python -m tests.golden --update      # rewrite them (a deliberate change to the diagnosis)

tests/test_golden.py runs the same comparison under pytest. A change that moves a decision, a code,
a posterior or an estimate beyond the tolerance fails it; a deliberate change regenerates the
fingerprints in the same commit, with the reason in the commit message.
"""

from .compare import differences, report
from .fingerprint import CASES, TOLERANCE, path_of, run_case

__all__ = ["CASES", "TOLERANCE", "differences", "path_of", "report", "run_case"]
