# Override: M3 of Section 5, the exponential performance function psi(t) of Remark 4 with
# psi0 = 1, psi_inf = 0.02, sigma = 2 (no finite settling; metrics use T1 = 0.5 s).
controller:
  ros__parameters:
    method: ppc
    performance:
      kind: exponential
      initial_bound: 1.0
      final_bound: 0.02
      sigma: 2.0
      settling_time: 0.5
