"""Outputs of a calibration: compensated G-code (:mod:`pkmcal.export.gcode`), firmware z maps
(:mod:`pkmcal.export.firmware`), Figures 6 to 9 (:mod:`pkmcal.export.plots`) and Table II
(:mod:`pkmcal.export.table2`)."""
