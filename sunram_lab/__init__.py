"""sunram_lab: MRI-guided robotic breast biopsy with the Sunram 7 (Kuijper 2024).

The library holds pure functions; notebooks in ``notebooks/`` tell the stories. Subpackages:
``robot`` (model, kinematics, workspace), ``imaging`` (DICOM volumes, MPR), ``calibration``
(markers, Procrustes), ``planning``, ``sim`` (the digital twin) and ``figures``.
"""

__version__ = "0.1.0"
