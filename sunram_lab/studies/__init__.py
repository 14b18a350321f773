"""One module per experiment of the thesis (II-G, Section III), as PySDM keeps one folder per paper.

Each module holds that experiment's settings (a frozen dataclass with the thesis's values as
defaults), its run functions and its comparison with the published numbers. Notebooks,
benchmarks and the command line call these; the method packages never import them.

========================  =============================================================
``kinematics``            II-B, III-5: FK of Table V, the III-5 IK pose (Table I, V)
``workspace``             III-1: Monte Carlo and IK maps, centre share, voxels (Fig. 9-10)
``marker_detection``      III-2: marker localisation, the 27-of-32 Otsu run (Table III)
``procrustes``            III-3: Procrustes residuals, ANOVA and Tukey (Table IV)
``calibration_budget``    III-2, III-3, IV-B/C: the lab's calibration error budget
``discretisation``        III-4: rounding, grid, joint effect, exact optimum (Table V)
``path_planning``         III-5: the Table II path, entry points (Fig. 8)
``path_execution``        III-5: the path run on the twin (Fig. 12-13, 8.81 mm, 1.28 mm)
``kalman_replay``         III-6: the Kalman filter replayed (Table VI, Fig. 14)
``closed_loop``           II-F, IV-F: whole procedures on the twin, open and closed loop
``across_worlds``         issue 19: the loop in the thesis, lab and harsh worlds, ablation
``live_session``          III-5: one live session's times at the lab's pace (notebook 07)
========================  =============================================================

``sweep`` is not an experiment: it is the executors the experiments run their seeds on (a local
process pool or a Dask cluster).

Import the module you need (``from sunram_lab.studies import discretisation``); this package
imports none of them itself, so one experiment's dependencies never load with another's.
"""
