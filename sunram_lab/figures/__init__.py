"""Every figure the notebooks draw, by meaning: ``thesis`` (one function per thesis figure, and
the reproduction's other plots) and ``live`` (a session's plots, drawn while it runs).

Each function takes an optional matplotlib ``ax`` (3D where the figure is 3D) and returns the
figure, so a notebook can save it through ``Report.figure``; ``from sunram_lab import figures``
then ``figures.fig9_monte_carlo_workspace(...)``.
"""

from .live import *  # noqa: F403
from .live import __all__ as _live
from .thesis import *  # noqa: F403
from .thesis import __all__ as _thesis

__all__ = [*_thesis, *_live]
