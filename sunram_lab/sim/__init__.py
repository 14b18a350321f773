"""The simulated world: the phantom scene (``scene``), 3D calibration scans (``scans``) and
the recipes of ``datasets/recipes`` (``datasets``, the ``sunram-lab datasets`` command)."""
