# Linearization of the Warp simulator by central finite differences of its step (float64, step
# dynamics.numdiff_eps; dgps/dynamics/numdiff.py): the analytic model with no derivative code.
kind: numdiff
