# The paper's parameter set exactly as printed (SONG et al. 2023, Section 5 and Table 2):
# M1 with ISTD R = 50, a = b = 5, c = 5/3; k1..k4 = 2, 5, 15, 10; k = 0.01;
# rho0 = 1, rho_inf = 0.02, alpha = 2, T1 = 0.5 s; the Section 5 plant; y_d = sin 2t.
# Only the choices the paper leaves open are ours: the 1 kHz control rate, the filter and
# differentiator start states (on the measurement / the input), x(0) = 0, and the torque
# clamp of 100 N m; every addition of the default (blend, widening, normalised coupling,
# cross-term weights, start rates) is switched off here explicitly.  With this set the error
# leaves the bound at about 0.37 s (docs/method.md).
/**:
  ros__parameters:
    rate_hz: 1000.0
    link_joint: fj_link
    motor_joint: fj_motor
    nominal:
      link_inertia: 0.45
      motor_inertia: 0.062
      stiffness: 15.0

plant:
  ros__parameters:
    link_inertia: 0.495      # 1.1 I_m (Section 5: delta1 contains 0.1 I_m q'')
    motor_inertia: 0.0682    # 1.1 J_m
    stiffness: 16.5          # 1.1 K_m
    gravity_torque: 5.0      # mgl; Eq.(1) uses 1/2 mgl sin q
    link_coulomb: 0.1
    motor_coulomb: 0.1
    link_viscous: 0.0
    motor_viscous: 0.0
    substeps: 4
    link_disturbance:
      sine_amplitudes: [0.1]
      sine_frequencies: [1.0]
      sine_phases: [0.0]
    motor_disturbance:
      sine_amplitudes: [0.1]
      sine_frequencies: [1.0]
      sine_phases: [0.0]

estimator:
  ros__parameters:
    filter_constant: 0.01

controller:
  ros__parameters:
    method: ppc
    k1: 2.0
    k2: 5.0
    k3: 15.0
    k4: 10.0
    torque_limit: 100.0
    bound_exit: clamp          # the law as printed: no restart of rho after |e| >= rho
    coupling: paper            # eps1 Gamma in Eq.(33), as printed
    motor_coupling: 1.0        # K_m eps2 in Eq.(39), as printed
    torque_coupling: 1.0       # eps3 in Eq.(43), as printed
    motor_feedforward: 1.0     # J_m lambda3_dot in Eq.(43), as printed
    reference_blend: none      # the law tracks y_d from t = 0
    bound_widening: none       # the prescribed rho only
    lock_recovery: none        # no hold-and-re-enter after a lasting saturation
    start_rates: zero          # virtual-control rates 0 on the first sample
    performance:
      kind: eftpf
      initial_bound: 1.0
      final_bound: 0.02
      settling_time: 0.5
      alpha: 2.0
    differentiator:
      kind: istd
      speed: 50.0
      a1: 5.0
      b1: 5.0
      c1_numerator: 5
      c1_denominator: 3
      a2: 5.0
      b2: 5.0
      c2_numerator: 5
      c2_denominator: 3
      substeps: 1
      initialization: input    # start on the input: the paper leaves it open

trajectory:
  ros__parameters:
    kind: sine
    amplitude: 1.0
    frequency: 2.0
