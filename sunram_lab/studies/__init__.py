"""One module per experiment of the thesis (II-G, Section III), as PySDM keeps one folder per paper.

Each module holds that experiment's settings (a frozen dataclass with the thesis's values as
defaults), its run functions and its comparison with the published numbers. Notebooks,
benchmarks and the command line call these; the method packages never import them.

========================  =============================================================
``workspace``             III-1: Monte Carlo and IK maps, centre share, voxels (Fig. 9-10)
``marker_detection``      III-2: marker localisation, the 27-of-32 Otsu run (Table III)
``procrustes``            III-3: Procrustes residuals, ANOVA and Tukey (Table IV)
``discretisation``        III-4: rounding, grid, joint effect, exact optimum (Table V)
``path_planning``         III-5: the Table II path, entry points (Fig. 8)
``path_execution``        III-5: the path run on the twin (Fig. 12-13, 8.81 mm, 1.28 mm)
``kalman_replay``         III-6: the Kalman filter replayed (Table VI, Fig. 14)
========================  =============================================================

Import the module you need (``from sunram_lab.studies import discretisation``); this package
imports none of them itself, so one experiment's dependencies never load with another's.
"""
