"""sphshell: SPH Reissner-Mindlin shells for geometrically nonlinear buckling.

Method: Lin, Naceur, Laksimi, Coutellier, CSMA 2013 (hal-01722090); see docs in README.
Units are consistent and user-chosen; the examples use mm, N, MPa, t/mm^3, s.
"""

__version__ = "0.1.0"
