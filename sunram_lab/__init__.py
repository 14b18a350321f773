"""sunram_lab: MRI-guided robotic breast biopsy with the Sunram 7 (Kuijper 2024).

The library holds pure functions; notebooks in ``notebooks/`` tell the stories. Subpackages:
``robot`` (model, kinematics, workspace), ``imaging`` (DICOM volumes and their writer, MPR),
``calibration`` (markers, Procrustes), ``planning``, ``feedback``, ``hardware`` (the devices'
clients); ``world`` (the simulated physics: phantom, scans, frames, robot errors), ``twin``
(the devices' twins), ``session``, ``studies``, ``figures``, ``widgets`` and ``cli``.
"""

__version__ = "0.1.0"
