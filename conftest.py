"""Test-wide settings for pytest over tests/, the doctests and nbval over notebooks/.

Notebooks write their reports through ``sunram_lab.report``; under test they go to a
temporary folder (the kernels nbval starts inherit this environment), not into the checkout.
"""

import os
import tempfile

os.environ.setdefault("SUNRAM_LAB_REPORTS", tempfile.mkdtemp(prefix="sunram_lab_reports_"))

# conftest files are plugins, not modules with doctests: collecting them as doctest modules
# imports several files all named ``conftest`` and trips pytest's import-mismatch check
collect_ignore_glob = ["tests/conftest.py", "tests/*/conftest.py"]
