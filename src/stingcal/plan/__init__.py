"""What to measure next: bench points, tare records and wind repeats that make a number more certain.

``design`` (optimal bench designs over a calibration's regressions), ``target`` (a constant, or a
reduced derivative of a wind run through the chain), ``bench`` (bench plans, their sessions to fill in,
and a check by simulating them), ``wind`` (repeats per condition for a target uncertainty),
``campaign`` (the plans from a store: the versions in effect, the rig's policy).
"""
