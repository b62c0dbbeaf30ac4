# Linearization of the Warp simulator by autodiff at the samples (our addition).
kind: analytic
