"""Test-wide settings for pytest over tests/, the doctests and nbval over notebooks/.

Notebooks write their reports through ``sunram_lab.report``; under test they go to a
temporary folder (the kernels nbval starts inherit this environment), not into the checkout,
and ``SUNRAM_LAB_QUICK=1`` makes their long sweeps small.
"""

import os
import tempfile

os.environ.setdefault("SUNRAM_LAB_REPORTS", tempfile.mkdtemp(prefix="sunram_lab_reports_"))
# notebooks read this to run their long sweeps small under test (notebook 06: 5 procedures per
# world and loop instead of 20); `sunram-lab reproduce` runs them whole
os.environ.setdefault("SUNRAM_LAB_QUICK", "1")
# two pytest workers on two cores (and the kernels nbval starts from them): OpenCV on one thread
# in each, as `sunram-lab reproduce` runs its kernels (cli.reproduce.OPENCV_THREADS)
os.environ.setdefault("OPENCV_FOR_THREADS_NUM", "1")

# conftest files are plugins, not modules with doctests: collecting them as doctest modules
# imports several files all named ``conftest`` and trips pytest's import-mismatch check
collect_ignore_glob = ["tests/conftest.py", "tests/*/conftest.py"]
