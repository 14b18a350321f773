"""The simulated world: the phantom scene (``scene``), 3D calibration scans (``scans``) and
the recipes of ``sunram_lab/data/recipes`` (``datasets``, the ``sunram-lab datasets`` command)."""
