# Linear-Gaussian dynamics fitted from samples: NIW posterior with a GMM prior over recent tuples.
kind: fitted
n_clusters: 20
max_buffer_iterations: 20
em_iters: 100
prior_strength: 1.0
