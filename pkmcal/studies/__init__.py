"""Research on top of the workflow: cross-validation of schemes (:mod:`~pkmcal.studies.evaluate`),
ground-truth verification on the simulator (:mod:`~pkmcal.studies.truth`), learning curves and
Monte Carlo studies (:mod:`~pkmcal.studies.study`), ``pkmcal compare``, the real bed meshes,
the demo and their figures."""
