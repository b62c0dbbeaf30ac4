# Linear-Gaussian dynamics fitted from samples: NIW posterior with a GMM prior over recent tuples.
kind: fitted
