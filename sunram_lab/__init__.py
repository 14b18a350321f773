"""sunram_lab: MRI-guided robotic breast biopsy with the Sunram 7 (Kuijper 2024).

The library holds pure functions; notebooks in ``notebooks/`` tell the stories. Subpackages:
``robot`` (model, kinematics, workspace), ``imaging`` (DICOM volumes and their writer, MPR),
``calibration`` (markers, Procrustes), ``planning``, ``feedback``, ``hardware`` (the devices'
clients); ``world`` (the simulated physics: phantom, scans, frames, robot errors), ``twin``
(the devices' twins), ``session``, ``studies``, ``figures``, ``widgets`` and ``cli``.
"""

__version__ = "0.1.0"


def lazy_exports(package: str, where: dict[str, str]):
    """``(__all__, __getattr__)`` for a package whose ``__init__`` hands on ``where``'s names
    (name -> module of the package), each module imported when one of its names is first
    used, so importing one module of the package does not import the others."""
    import importlib

    def __getattr__(name):
        if name in where:
            return getattr(importlib.import_module(f".{where[name]}", package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return list(where), __getattr__

