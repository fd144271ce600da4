# Override: M2 of Section 5, the performance function xi(t) of Remark 5 with
# xi0 = 1, xi_inf = 0.02, eta = 1, lambda = 2 (T1 = xi0^eta / (eta lambda) = 0.5 s).
controller:
  ros__parameters:
    method: ppc
    performance:
      kind: xi
      initial_bound: 1.0
      final_bound: 0.02
      eta: 1.0
      lambda_rate: 2.0
      settling_time: 0.5       # xi derives its own T1 (0.5 s); kept for the metrics
