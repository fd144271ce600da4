# Override: M4 of Section 5, a PD controller with K_P = 10, K_D = 10. The paper does not say
# which error it feeds back; we use the collocated motor error (theta - y_d), the classical
# choice for a flexible joint. pd_feedback: link gives the non-collocated alternative.
# The performance bound is still computed, so the metrics check M4 against the same rho.
controller:
  ros__parameters:
    method: pd
    kp: 10.0
    kd: 10.0
    pd_feedback: motor
